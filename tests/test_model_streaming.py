"""Streamed fits: chunked sources give the in-memory model (terms, coefficients, statistics,
summary) to rounding, on one process or a dask cluster; the accumulator's edge cases."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest
import xarray as xr

import tunnelsid as ts
from tunnelsid import data as tsdata
from tunnelsid.chunked import open_chunked
from tunnelsid.errors import BadInput
from tunnelsid.model import SufficientStatistics, fit
from tunnelsid.model.streaming import RowStats

FACTORS = ["alpha", "beta"]
# rounding: the streamed coefficients come from the candidates' Gram matrix (condition ~1e3
# squared), the in-memory ones from a QR of the data: agreement to ~1e-10 relative
RTOL = 1e-8


def _table(seed: int = 1, n: int = 3000, coloured: bool = False) -> pd.DataFrame:
    """Replicated settings (13 alpha x 3 beta commanded, measured with 0.01 deg noise), a
    drifting covariate T, and white or AR(1) (rho 0.97: ~200 correlated lags) noise."""
    rng = np.random.default_rng(seed)
    a_set = rng.choice(np.linspace(-4, 20, 13), n)
    b_set = rng.choice([-5.0, 0.0, 5.0], n)
    alpha = a_set + rng.normal(0, 0.01, n)
    beta = b_set + rng.normal(0, 0.01, n)
    w = rng.normal(0, 0.003, n)
    if coloured:
        e = np.zeros(n)
        for i in range(1, n):
            e[i] = 0.97 * e[i - 1] + w[i]
        w = e
    cl = 0.1 + 0.08 * alpha - 0.001 * alpha**2 + 0.002 * alpha * beta + w
    cl[n // 3] += 0.06  # one spike of 20 sigma: an outlier by the Bonferroni test
    return pd.DataFrame(
        {
            "alpha": alpha,
            "beta": beta,
            "alpha_set": a_set,
            "beta_set": b_set,
            "T": 20 + 0.001 * np.arange(n) + rng.normal(0, 0.3, n),
            "CL": cl,
            "time": 0.1 * np.arange(n),
        }
    )


def assert_same_model(memory: ts.Model, streamed: ts.Model) -> None:
    assert [str(t) for t in streamed.terms] == [str(t) for t in memory.terms]
    np.testing.assert_allclose(streamed.coefficients, memory.coefficients, rtol=RTOL)
    np.testing.assert_allclose(streamed.std_errors, memory.std_errors, rtol=1e-7)
    for key in ("rms_fit", "pse", "r2", "sigma", "press", "noise_sigma", "n_points"):
        a, b = getattr(memory, key), getattr(streamed, key)
        assert (a is None) == (b is None), key
        if a is not None:
            assert b == pytest.approx(a, rel=1e-8), key
    for key in ("press_rms", "max_leverage", "n_outliers", "replicate_factors", "n_excluded"):
        a, b = memory.info[key], streamed.info[key]
        assert b == (pytest.approx(a, rel=1e-8) if isinstance(a, float) else a), key
    assert [o["row"] for o in streamed.info["outliers"]] == [
        o["row"] for o in memory.info["outliers"]
    ]
    rc_m, rc_s = memory.info["residual_correlation"], streamed.info["residual_correlation"]
    assert rc_s["lags"] == rc_m["lags"] and rc_s["order"] == rc_m["order"]
    np.testing.assert_allclose(
        streamed.info["std_errors_coloured"], memory.info["std_errors_coloured"], rtol=1e-7
    )
    # the same summary, but for the equal-variance test of the replicate groups (a test on
    # medians, which a streamed fit does not compute: its weights are equal, untested)
    assert streamed.summary() == re.sub(r" \(Brown-Forsythe p = [^)]*\)", "", memory.summary())


def test_mof_on_a_dask_backed_dataset_is_the_in_memory_fit():
    df = _table()
    memory = fit(df, "CL", factors=FACTORS, max_order=3)
    streamed = fit(tsdata.from_frame(df).chunk({"point": 700}), "CL", factors=FACTORS)
    assert [str(t) for t in memory.terms] == ["1", "alpha", "alpha^2", "alpha*beta"]
    assert memory.noise_sigma is not None and memory.info["n_outliers"] > 0
    # beta at 3 levels supports no beta^3: the streamed levels restrict the candidates alike
    assert "beta^3" in memory.info["selection"]["unsupported_candidates"]
    assert_same_model(memory, streamed)
    assert streamed.info["streamed"]["chunks"] == 5
    assert streamed.info["streamed"]["passes"] == 3  # white residuals: no lag pass


def test_measured_factors_without_setpoints_group_by_the_in_memory_rule():
    # no alpha_set / beta_set: replicates are readbacks within the tolerance (0.5 % of the
    # range), grouped chunk by chunk by the one rule of tunnelsid.replicates
    df = _table(seed=5).drop(columns=["alpha_set", "beta_set"])
    memory = fit(df, "CL", factors=FACTORS, max_order=3)
    streamed = fit(tsdata.from_frame(df).chunk({"point": 650}), "CL", factors=FACTORS)
    assert memory.info["df_pure_error"] == 3000 - 39  # 13 x 3 settings
    assert streamed.info["df_pure_error"] == memory.info["df_pure_error"]
    assert_same_model(memory, streamed)


def test_coloured_residuals_longer_than_a_chunk_take_a_fourth_pass_and_match():
    df = _table(seed=2, n=1500, coloured=True)
    memory = fit(df, "CL", terms=["1", "alpha", "alpha^2", "alpha*beta", "T"])
    chunked = tsdata.from_frame(df).chunk({"point": 40})  # chunks shorter than the lags
    streamed = fit(chunked, "CL", terms=["1", "alpha", "alpha^2", "alpha*beta", "T"])
    assert memory.info["residual_correlation"]["lags"] > 40
    assert streamed.info["streamed"]["passes"] == 4
    assert_same_model(memory, streamed)


def test_short_correlation_takes_the_probe_lags_in_three_passes_and_matches():
    # AR(1) rho 0.15: a window of 5 lags, within the 8 the rows pass takes in every chunk
    # (chunks of 150 rows: some look white on their own)
    df = _table(seed=3, n=3000)
    rng = np.random.default_rng(9)
    w, e = rng.normal(0, 0.003, 3000), np.zeros(3000)
    for i in range(1, 3000):
        e[i] = 0.15 * e[i - 1] + w[i]
    df["CL"] = 0.1 + 0.08 * df.alpha - 0.001 * df.alpha**2 + 0.002 * df.alpha * df.beta + e
    terms = ["1", "alpha", "alpha^2", "alpha*beta"]
    memory = fit(df, "CL", terms=terms)
    streamed = fit(tsdata.from_frame(df).chunk({"point": 150}), "CL", terms=terms)
    assert memory.info["residual_correlation"]["lags"] == 5
    assert streamed.info["streamed"]["passes"] == 3
    assert_same_model(memory, streamed)


def test_spline_candidates_and_excluded_rows_stream_like_the_in_memory_fit():
    df = _table(seed=3)
    df.loc[[5, 17, 2900], "CL"] = np.nan
    opts = {"factors": FACTORS, "max_order": 2, "candidates": ["max(alpha-10,0)^2"]}
    memory = fit(df, "CL", exclude_nonfinite=True, **opts)
    streamed = fit(
        tsdata.from_frame(df).chunk({"point": 1000}), "CL", exclude_nonfinite=True, **opts
    )
    assert memory.info["n_excluded"] == 3
    assert_same_model(memory, streamed)
    with pytest.raises(BadInput, match="rows have NaN or inf in CL"):
        fit(tsdata.from_frame(df).chunk({"point": 1000}), "CL", **opts)


def test_files_zarr_and_a_folder_of_campaigns_stream_as_one_table(tmp_path):
    df = _table(seed=4)
    parts = [df.iloc[:1000], df.iloc[1000:2200], df.iloc[2200:]]
    for i, part in enumerate(parts):
        (tmp_path / "campaigns" / f"c{i}").mkdir(parents=True)
        tsdata.write_table(
            part.reset_index(drop=True), tmp_path / "campaigns" / f"c{i}" / "points.nc"
        )
    part_csv = tmp_path / "last.csv"
    parts[2].to_csv(part_csv, index=False)
    tsdata.from_frame(df).chunk({"point": 800}).to_zarr(tmp_path / "all.zarr", zarr_format=2)
    memory = fit(df, "CL", factors=FACTORS)
    folder = fit(tmp_path / "campaigns", "CL", factors=FACTORS)
    assert folder.info["streamed"]["chunks"] == 3
    assert_same_model(memory, folder)
    files = [tmp_path / "campaigns" / "c0" / "points.nc", tmp_path / "campaigns" / "c1", part_csv]
    assert_same_model(memory, fit(files, "CL", factors=FACTORS))
    store = fit(str(tmp_path / "all.zarr"), "CL", factors=FACTORS)
    assert store.info["streamed"]["chunks"] == 4
    assert_same_model(memory, store)
    big = fit(tmp_path / "campaigns" / "c1" / "points.nc", "CL", factors=FACTORS, stream=True)
    assert big.info["streamed"]["chunks"] == 1
    with pytest.raises(BadInput, match="no column 'Cm'"):
        fit(tmp_path / "campaigns", "Cm", factors=FACTORS)


def test_confirmation_points_are_held_out_of_a_streamed_fit_and_stated():
    df = _table(seed=12, n=2000)
    df["confirmation"] = (np.arange(len(df)) % 25 == 0).astype(int)  # 80 held out
    memory = fit(df, "CL", factors=FACTORS)
    streamed = fit(tsdata.from_frame(df).chunk({"point": 600}), "CL", factors=FACTORS)
    assert memory.n_points == 1920 and memory.confirmation["n"] == 80
    assert_same_model(memory, streamed)  # the summary carries the confirmation line
    assert streamed.info["streamed"]["confirmation_points_held_out"] == 80


def test_time_out_of_order_is_named_instead_of_sorted():
    df = _table(seed=5, n=1200).iloc[::-1].reset_index(drop=True)
    streamed = fit(tsdata.from_frame(df).chunk({"point": 500}), "CL", factors=FACTORS)
    assert streamed.info["residual_correlation"]["order"] == "stream (not sorted by time)"


def test_settings_beyond_the_cap_are_not_tracked_and_later_chunks_form_no_cells(monkeypatch):
    from tunnelsid.model import streaming

    monkeypatch.setattr(streaming, "GROUP_CAP", 100)
    formed = []
    group_cells = streaming._Problem.group_cells
    monkeypatch.setattr(
        streaming._Problem,
        "group_cells",
        lambda self, *a: formed.append(1) or group_cells(self, *a),
    )
    rng = np.random.default_rng(8)  # scattered readbacks: about one setting per point
    df = pd.DataFrame({"alpha": rng.uniform(-4, 20, 600), "beta": rng.uniform(-10, 10, 600)})
    df["CL"] = 0.1 + 0.08 * df.alpha + 0.002 * df.alpha * df.beta + rng.normal(0, 0.003, 600)
    terms = ["1", "alpha", "alpha*beta"]
    memory = fit(df, "CL", terms=terms)
    streamed = fit(tsdata.from_frame(df).chunk({"point": 50}), "CL", terms=terms)
    why = streamed.info["streamed"]["replicates"]
    assert why == "not tracked (more than 100 distinct settings)"
    assert streamed.noise_sigma is None and streamed.lack_of_fit is None
    np.testing.assert_allclose(streamed.coefficients, memory.coefficients, rtol=RTOL)
    assert 3 <= len(formed) < 12  # once the cells merged are lost, later chunks form none


def test_a_dask_cluster_gives_the_same_model_bit_for_bit():
    distributed = pytest.importorskip("distributed")
    df = _table(seed=6, n=4000)
    ds = tsdata.from_frame(df).chunk({"point": 400})
    local = fit(ds, "CL", factors=FACTORS)
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        on_cluster = fit(ds, "CL", factors=FACTORS, scheduler=client)
        by_address = fit(ds, "CL", factors=FACTORS, scheduler=cluster.scheduler_address)
    # partial statistics merged in chunk order: identical whatever the workers' timing
    np.testing.assert_array_equal(on_cluster.coefficients, local.coefficients)
    np.testing.assert_array_equal(by_address.covariance, local.covariance)
    assert on_cluster.summary() == local.summary()
    assert on_cluster.info["streamed"]["scheduler"].startswith("inproc://")


def test_an_unreachable_scheduler_is_bad_input():
    pytest.importorskip("distributed")
    ds = tsdata.from_frame(_table(n=200)).chunk({"point": 100})
    with pytest.raises(BadInput, match="scheduler"):
        fit(ds, "CL", factors=FACTORS, scheduler=12)


# -- the pieces -------------------------------------------------------------------------------
def test_accumulator_without_ranges_takes_the_first_chunk_and_splits_large_chunks():
    df = _table(seed=7, n=2000)
    ranged = SufficientStatistics.for_factors(
        FACTORS, "CL", 3, ranges={f: (df[f].min(), df[f].max()) for f in FACTORS}
    )
    ranged.update(df)
    free = SufficientStatistics.for_factors(FACTORS, "CL", 3, chunk_rows=128)
    free.update(df)  # one call, 16 slices of at most 128 rows
    np.testing.assert_allclose(free.gram, ranged.gram, rtol=1e-10, atol=1e-8)
    assert [str(t) for t in free.select().terms] == [str(t) for t in ranged.select().terms]
    with pytest.raises(BadInput, match="no ranges"):
        SufficientStatistics.for_factors(FACTORS, "CL", 3).select()


@pytest.mark.parametrize("method", ["gram", "qr"])
def test_accumulators_with_their_own_default_shifts_merge_exactly(method):
    df = _table(seed=8, n=1500)
    ranges = {f: (df[f].min(), df[f].max()) for f in FACTORS}
    whole = SufficientStatistics.for_factors(FACTORS, "CL", 3, ranges=ranges, method=method)
    whole.update(df)
    a = SufficientStatistics.for_factors(FACTORS, "CL", 3, ranges=ranges, method=method)
    b = SufficientStatistics.for_factors(FACTORS, "CL", 3, ranges=ranges, method=method)
    a.update(df.iloc[:600])
    b.update(df.iloc[600:])
    assert a.z_shift != b.z_shift  # each its first chunk's mean
    a.merge(b)
    G = a.shifted(whole.z_shift).gram
    np.testing.assert_allclose(G, whole.gram, rtol=1e-9, atol=1e-9 * np.abs(whole.gram).max())
    sel_a, sel_w = a.select(), whole.select()
    assert sel_a.terms == sel_w.terms
    np.testing.assert_allclose(sel_a.coefficients, sel_w.coefficients, rtol=1e-8)


def test_row_statistics_merge_lag_products_across_the_seam():
    rng = np.random.default_rng(10)
    e = rng.normal(size=50)
    L = 6

    def part(v: np.ndarray) -> RowStats:
        r = RowStats(1, L, 0, n=v.size, xtx=np.zeros((1, 1)))
        r.auto = np.array(
            [float(v[: v.size - k] @ v[k:]) if k < v.size else 0.0 for k in range(L + 1)]
        )
        r.head_e, r.tail_e = v[:L].copy(), v[-L:].copy()
        return r

    merged = part(e[:20]).merge(part(e[20:23])).merge(part(e[23:]))  # a chunk shorter than L
    np.testing.assert_allclose(merged.auto, part(e).auto, rtol=1e-12)


def test_a_chunk_reads_its_own_blocks_and_slices_columns_held_in_memory():
    import dask

    ds = xr.Dataset({"a": ("point", np.arange(10.0)), "b": ("point", 2 * np.arange(10.0))})
    ds = ds.chunk({"point": 4}).assign(c=("point", 3 * np.arange(10.0)))  # c not dask
    chunks = open_chunked(ds).chunks
    assert [(c.start, c.stop) for c in chunks] == [(0, 4), (4, 8), (8, 10)]
    for chunk in chunks:
        rows = np.arange(chunk.start, chunk.stop, dtype=float)
        want = {"c": 3 * rows, "a": rows, "b": 2 * rows}
        for got in (chunk.load(list(want)), dask.compute(chunk.delayed(list(want)))[0]):
            assert list(got) == list(want)
            for name, values in want.items():
                np.testing.assert_array_equal(got[name], values)


def test_open_chunked_names_what_it_cannot_read(tmp_path):
    with pytest.raises(BadInput, match="no such file"):
        open_chunked([tmp_path / "missing.nc"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(BadInput, match="holds no points.nc"):
        open_chunked(tmp_path / "empty")
    bad = xr.Dataset({"x": ("sample", np.arange(3.0))})
    with pytest.raises(BadInput, match="no dimension 'point'"):
        open_chunked(bad)


def test_cli_fits_several_campaigns_streamed_and_refuses_in_memory_only_options(tmp_path, capsys):
    import json

    from tunnelsid.cli import main

    df = _table(seed=11, n=1500)
    paths = []
    for i, part in enumerate([df.iloc[:700], df.iloc[700:]]):
        paths.append(tmp_path / f"c{i}.nc")
        tsdata.write_table(part.reset_index(drop=True), paths[-1])
    code = main(["fit", *map(str, paths), "--response", "CL", "--factors", "alpha,beta", "--json"])
    out = capsys.readouterr().out
    assert code == 0
    model = json.loads(out)
    memory = fit(df, "CL", factors=FACTORS)
    assert model["terms"] == [str(t) for t in memory.terms]
    np.testing.assert_allclose(model["coefficients"], memory.coefficients, rtol=RTOL)
    assert model["info"]["streamed"]["chunks"] == 2
    code = main(
        ["fit", str(paths[0]), "-r", "CL", "--factors", "alpha", "--stream", "--add", "beta"]
    )
    assert code == 2
    assert "need the data in memory" in capsys.readouterr().err


def test_a_streamed_fit_weights_points_equally_and_refuses_other_weights():
    df = _table(seed=11, n=400)
    chunked = tsdata.from_frame(df).chunk({"point": 100})
    equal = fit(chunked, "CL", terms=["1", "alpha"], weights=None)
    assert equal.info["weights"]["source"] == "equal"
    with pytest.raises(BadInput, match="weights need the data in memory"):
        fit(chunked, "CL", terms=["1", "alpha"], weights="T")
    with pytest.raises(BadInput, match="unknown option 'splinez' for a streamed fit"):
        fit(chunked, "CL", terms=["1", "alpha"], splinez=1)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("alpha,CL\n1,0.1\n2,oops\n3,0.3\n", "column 'CL' is not numeric"),
        ("alpha,alpha,CL\n1,1,0.1\n2,2,0.2\n", "column 'alpha' appears more than once"),
    ],
)
def test_a_streamed_table_that_is_not_numbers_is_one_line_of_bad_input(tmp_path, text, message):
    """Streamed files get the in-memory reader's checks: a text cell and a repeated header
    column are a BadInput naming the column, not a conversion traceback or a silent
    ``alpha.1``; a DataFrame with a text column likewise."""
    path = tmp_path / "points.csv"
    path.write_text(text)
    with pytest.raises(BadInput, match=re.escape(message)):
        fit([path, path], "CL", terms=["1", "alpha"])
    frame = pd.DataFrame({"alpha": [1.0, 2.0, 3.0], "CL": ["0.1", "x", "0.3"]})
    with pytest.raises(BadInput, match="column 'CL' is not numeric"):
        fit(frame, "CL", terms=["1", "alpha"], stream=True)


def test_replicates_among_scattered_settings_split_across_chunks_and_files_are_found(tmp_path):
    # 5 measured factors, scattered: each factor alone repeats within its tolerance (about
    # 10 points per cell of 0.5 % of the range) but the joint settings do not, but for 40
    # planted replicate pairs whose twins sit 700 rows on: in another chunk, 10 in the other
    # file
    rng = np.random.default_rng(31)
    names = ["alpha", "beta", "de", "da", "dr"]
    X = rng.uniform(-10, 10, (2000, 5))
    sources = np.r_[rng.permutation(300)[:30], 400 + rng.permutation(300)[:10]]
    X[sources + 700] = X[sources] + rng.normal(0, 0.005, (40, 5))
    df = pd.DataFrame(X, columns=names)
    df["CL"] = 0.1 + 0.08 * df.alpha + 0.01 * df.beta * df.de + rng.normal(0, 0.003, 2000)
    terms = ["1", "alpha", "beta*de", "da", "dr"]
    memory = fit(df, "CL", terms=terms)
    assert memory.info["df_pure_error"] == 40
    for part, rows in (("a", slice(0, 1000)), ("b", slice(1000, 2000))):
        tsdata.write_table(df.iloc[rows].reset_index(drop=True), tmp_path / f"{part}.nc")
    files = fit([tmp_path / "a.nc", tmp_path / "b.nc"], "CL", terms=terms, read_rows=300)
    assert files.info["streamed"]["chunks"] == 8
    np.testing.assert_allclose(files.coefficients, memory.coefficients, rtol=RTOL)
    assert files.info["df_pure_error"] == 40
    assert files.noise_sigma == pytest.approx(memory.noise_sigma, rel=1e-9)
    assert files.lack_of_fit["F"] == pytest.approx(memory.lack_of_fit["F"], rel=1e-9)


def test_a_factor_swept_as_a_continuum_is_left_unrestricted_as_in_memory(monkeypatch):
    # alpha swept densely (a chain of settings in every chunk: its cells stop being formed
    # after the first chunk), beta at 3 levels (beta^3 unsupported), both measured
    from tunnelsid.model import streaming

    formed = []
    of = streaming.SettingCells.of
    monkeypatch.setattr(
        streaming.SettingCells, "of", lambda *a, **k: formed.append(a[0].shape) or of(*a, **k)
    )
    rng = np.random.default_rng(32)
    n = 2400
    alpha = np.tile(np.linspace(-4, 20, 800), 3) + rng.normal(0, 0.01, n)
    beta = np.repeat([-5.0, 0.0, 5.0], 800) + rng.normal(0, 0.01, n)
    df = pd.DataFrame({"alpha": alpha, "beta": beta})
    df["CL"] = 0.1 + 0.08 * alpha - 0.001 * alpha**2 + 0.002 * alpha * beta
    df["CL"] += rng.normal(0, 0.003, n)
    memory = fit(df, "CL", factors=FACTORS, max_order=3, weights=None)
    formed.clear()
    streamed = fit(tsdata.from_frame(df).chunk({"point": 400}), "CL", factors=FACTORS)
    unsupported = memory.info["selection"]["unsupported_candidates"]
    assert "beta^3" in unsupported and not any("alpha^" in t for t in unsupported)
    assert streamed.info["selection"]["unsupported_candidates"] == unsupported
    np.testing.assert_allclose(streamed.coefficients, memory.coefficients, rtol=RTOL)
    assert [str(t) for t in streamed.terms] == [str(t) for t in memory.terms]
    # 6 chunks: the joint cells and beta's levels in each, alpha's in the first only
    assert len(formed) == 6 + 6 + 1
