"""Replicate groups by tolerance and the one pure-error rule (model, diagnosis, live model).

Tables are generated here the way another facility's CSV arrives: measured factor values
(no ``<factor>_set`` columns), replicated points jittered by the rig's positioning error,
randomised order. Noise bounds are the two-sided 99.9 % chi-square interval of the pure
error's degrees of freedom: s^2 df / sigma^2 ~ chi2(df).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats

import tunnelsid as ts
from tunnelsid import data as tsdata
from tunnelsid.errors import BadInput
from tunnelsid.replicates import CellParts

SIGMA = 0.002  # true noise of the response
JITTER = 0.01  # deg: positioning repeatability of the measured factors


def chi2_bounds(df: int, sigma: float = SIGMA, level: float = 1e-3) -> tuple[float, float]:
    """Two-sided interval of an estimated sigma with ``df`` degrees of freedom."""
    lo = sigma * np.sqrt(stats.chi2.ppf(level / 2, df) / df)
    hi = sigma * np.sqrt(stats.chi2.isf(level / 2, df) / df)
    return lo, hi


def truth(alpha, beta, de):
    a = np.radians(alpha)
    return 0.1 + 4.5 * a - 2.0 * a**2 + 0.01 * beta * a + 0.012 * de


def foreign_table(seed: int = 1, n_unique: int = 60, repeats=(4, 4, 3, 3)) -> pd.DataFrame:
    """Randomised points with 4 replicated settings (14 extra points), measured factors."""
    rng = np.random.default_rng(seed)
    nominal = rng.uniform([-4.0, -8.0, -15.0], [18.0, 8.0, 15.0], (n_unique, 3))
    rows = [nominal]
    for i, k in enumerate(repeats):
        rows.append(np.repeat(nominal[i : i + 1], k, axis=0))
    nom = np.vstack(rows)
    meas = nom + rng.normal(0.0, JITTER, nom.shape)
    df = pd.DataFrame(meas, columns=["alpha", "beta", "de"])
    df["CL"] = truth(df.alpha, df.beta, df.de) + rng.normal(0.0, SIGMA, len(df))
    df["point"] = np.arange(1, len(df) + 1)
    order = rng.permutation(len(df))
    return df.iloc[order].reset_index(drop=True), nom[order]


def test_measured_replicates_group_within_the_tolerance_and_others_stand_alone():
    df, nom = foreign_table()
    labels = tsdata.replicate_groups(df, ["alpha", "beta", "de"])
    truth_labels = pd.factorize(pd.Series([tuple(r) for r in nom]))[0]
    # same partition as the nominal settings
    pairs = pd.crosstab(labels, truth_labels)
    assert (pairs.gt(0).sum(axis=1) == 1).all() and (pairs.gt(0).sum(axis=0) == 1).all()
    assert len(np.unique(labels)) == 60


def test_points_straddling_a_cell_edge_still_group():
    tol = tsdata.REPLICATE_FRACTION * 10.0  # of the range 0 .. 10 below
    edge = 100 * tol  # a cell boundary of the hash grid (cells start at the minimum, 0)
    x = np.array([0.0, edge - 0.2 * tol, edge + 0.2 * tol, 10.0])
    labels = tsdata.replicate_groups(pd.DataFrame({"alpha": x}), ["alpha"])
    assert labels[1] == labels[2] and len(np.unique(labels)) == 3


def test_a_dense_sweep_is_no_replicate_group_and_a_unique_factor_gives_none():
    sweep = pd.DataFrame({"alpha": np.linspace(0.0, 10.0, 2001)})  # 0.005 deg apart
    assert len(np.unique(tsdata.replicate_groups(sweep, ["alpha"]))) == 2001
    df, _ = foreign_table()
    df["T"] = np.linspace(290.0, 300.0, len(df))  # never repeats within 0.5 % of its range
    labels = tsdata.replicate_groups(df, ["alpha", "T"], {"T": 0.001})
    assert len(np.unique(labels)) == len(df)


def test_tolerance_from_readback_spread_fraction_and_per_factor_values():
    df = pd.DataFrame({"alpha": [0.0, 5.0, 10.0], "alpha_std": [0.02, 0.03, 0.04]})
    df["beta"], df["beta_set"] = [0.1, 0.0, 0.0], [0.0, 0.0, 0.0]
    tol = tsdata.replicate_tolerance(df, ["alpha"])
    assert tol["alpha"] == pytest.approx(tsdata.READBACK_SIGMAS * 0.03)
    assert tsdata.replicate_tolerance(df, ["alpha"], 0.01)["alpha"] == pytest.approx(0.1)
    assert tsdata.replicate_tolerance(df, ["alpha"], {"alpha": 0.2})["alpha"] == 0.2
    # commanded values group exactly, whatever the tolerance
    assert len(np.unique(tsdata.replicate_groups(df, ["beta"], 0.5))) == 1
    assert tsdata.parse_tolerance("alpha=0.1,beta=0.05") == {"alpha": 0.1, "beta": 0.05}
    for bad in ("-1", "alpha=", "x=nan", "many"):
        with pytest.raises(BadInput, match="replicate-tolerance"):
            tsdata.parse_tolerance(bad)
    with pytest.raises(BadInput, match="data has no column 'mach'"):
        tsdata.replicate_tolerance(df, ["alpha"], {"mach": 0.01})


def test_pure_error_regresses_covariates_out_within_groups():
    rng = np.random.default_rng(3)
    groups = np.repeat(np.arange(10), 4)
    time = np.arange(40.0)
    y = groups * 1.0 + 0.05 * time + rng.normal(0, SIGMA, 40)
    ss, df = tsdata.pure_error(y, groups, covariates=time[:, None])
    assert df == 40 - 10 - 1
    lo, hi = chi2_bounds(df)
    assert lo < np.sqrt(ss / df) < hi
    ss_raw, _ = tsdata.pure_error(y, groups)
    assert np.sqrt(ss_raw / 30) > 10 * SIGMA  # the drift counted as noise without it


def test_fit_on_a_foreign_table_reports_the_noise_from_its_replicates():
    df, _ = foreign_table()
    model = ts.fit(df, response="CL", factors=["alpha", "beta", "de"], max_order=2)
    df_pe = model.info["df_pure_error"]
    assert df_pe == 14 - 4 + 4 - 4 + 4  # 4 groups of 5, 5, 4, 4 points: 14 dof
    lo, hi = chi2_bounds(df_pe)
    assert lo < model.noise_sigma < hi
    assert model.info["replicate_factors"] == ["alpha", "beta", "de"]
    d = ts.diagnose(df, model)
    assert d.noise_sigma == pytest.approx(model.noise_sigma, rel=1e-9)
    assert d.lack_of_fit is not None and d.lack_of_fit["df_pe"] == df_pe
    assert d.at_noise_floor, d.summary()


def test_no_replicates_says_so_and_prints_no_noise_floor():
    rng = np.random.default_rng(5)
    df = pd.DataFrame({"alpha": rng.uniform(-4, 18, 50), "beta": rng.uniform(-8, 8, 50)})
    df["CL"] = truth(df.alpha, df.beta, 0.0) + rng.normal(0, SIGMA, 50)
    model = ts.fit(df, response="CL", terms="1,alpha,alpha^2,beta,alpha*beta")
    assert model.noise_sigma is None and model.lack_of_fit is None
    assert tsdata.NO_REPLICATES in model.summary()
    d = ts.diagnose(df, model)
    out = d.to_json()
    assert out["noise_sigma"] is None and out["noise"] == tsdata.NO_REPLICATES
    assert "noise floor" not in d.statement and tsdata.NO_REPLICATES in d.statement
    assert "noise floor" not in d.summary()


def test_user_named_factors_and_tolerance_reach_the_fit_and_the_diagnosis():
    df, _ = foreign_table()
    df["alpha"] = df.alpha + np.random.default_rng(9).normal(0, 0.3, len(df))  # sloppier rig
    model = ts.fit(df, response="CL", factors=["alpha", "beta", "de"], max_order=2)
    few = model.info["df_pure_error"]
    model = ts.fit(
        df,
        response="CL",
        factors=["alpha", "beta", "de"],
        max_order=2,
        replicate_tolerance={"alpha": 1.5},
    )
    assert model.info["df_pure_error"] == 14 > few
    d = ts.diagnose(df, model)  # the model's tolerance by default
    assert d.lack_of_fit["df_pe"] == 14
    d = ts.diagnose(df, model, replicate_factors=["beta", "de"], replicate_tolerance=0.01)
    assert d.to_json()["replicate_factors"] == ["beta", "de"]


def test_the_live_model_takes_the_noise_from_the_same_rule():
    from tunnelsid.campaign.live import LiveModel, candidate_points
    from tunnelsid.terms import parse_terms

    df, _ = foreign_table()
    ranges = {f: [float(df[f].min()), float(df[f].max())] for f in ("alpha", "beta", "de")}
    terms = parse_terms("1,alpha,alpha^2,beta,de,alpha*beta")
    ref = ts.fit(df, response="CL", terms=terms)
    for method in ("terms", "mof"):
        live = LiveModel(
            ["CL"], list(ranges), terms, candidate_points(ranges), method=method, ranges=ranges
        )
        for row in df.to_dict("records"):
            live.add(row)
        got = live.report()["models"]["CL"]
        assert got["noise_sigma"] == pytest.approx(ref.noise_sigma, rel=1e-9), method


def test_a_stall_the_model_misses_is_lack_of_fit_not_noise():
    """The issue's case: the noise from the replicates stays at the truth (not the residual
    spread) when the model misses a stall, the lack-of-fit test sees it, and the diagnosis
    names the missing break instead of calling the points outliers."""
    df, _ = foreign_table()
    df["CL"] = df.CL - 0.03 * np.maximum(df.alpha - 12.0, 0.0) ** 1.5  # a stall past 12 deg
    model = ts.fit(df, response="CL", terms="1,alpha,alpha^2,beta,de,alpha*beta")
    assert model.rms_fit > 3 * SIGMA  # the residual holds the stall
    lo, hi = chi2_bounds(model.info["df_pure_error"])
    assert lo < model.noise_sigma < hi
    assert model.lack_of_fit["p"] < 1e-6
    d = ts.diagnose(df, model)
    assert not d.at_noise_floor and d.outliers == []
    assert "alpha" in d.suggestions[0].variables and d.suggestions[0].significant


def _streamed_groups(df: pd.DataFrame, factors: list[str], values: np.ndarray, step: int):
    """The streamed form of the rule: cells of each chunk (tolerances and anchors of the whole
    table), merged chunk by chunk; returns the merged cells and the row labels."""
    from tunnelsid.replicates import SettingCells, setting_cells

    tol = tsdata.replicate_tolerance(df, factors)
    cols, exact = [], []
    for f in factors:
        x, ex = tsdata._grouping_column(df, f)
        cols.append(x)
        exact.append(ex)
    X = np.column_stack(cols)
    lo = np.nanmin(X, axis=0)
    tols = np.array([tol[f] for f in factors])
    cells = np.column_stack(
        [setting_cells(X[:, d], lo[d], tols[d], exact[d]) for d in range(len(factors))]
    )
    parts = [
        SettingCells.of(cells[a : a + step], values[a : a + step], X[a : a + step])
        for a in range(0, len(df), step)
    ]
    merged = parts[0]
    for chunk in parts[1:]:
        merged = merged.merge(chunk)
    linked = ~np.asarray(exact)
    return merged, merged.row_groups(cells, linked, tols), linked, tols, parts


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """Rows labelled -1 stand alone (a group of one)."""
    a = np.where(a < 0, -1 - np.arange(a.size), a)
    b = np.where(b < 0, -1 - np.arange(b.size), b)
    pairs = pd.crosstab(a, b).gt(0)
    return bool((pairs.sum(axis=1) == 1).all() and (pairs.sum(axis=0) == 1).all())


def test_cells_merged_chunk_by_chunk_give_the_groups_and_pure_error_of_the_table():
    # measured alpha (replicates straddling cell edges), a dense alpha sweep (a chain: its
    # points stand alone), commanded beta, an integer block label, a drifting covariate
    rng = np.random.default_rng(21)
    settings = np.repeat(np.linspace(0, 10, 11), 6)
    sweep = np.linspace(12.0, 14.0, 120)  # closer than the tolerance: a continuum
    alpha = np.concatenate([settings + rng.normal(0, 0.01, settings.size), sweep])
    n = alpha.size
    df = pd.DataFrame(
        {
            "alpha": alpha,
            "beta": np.zeros(n),
            "beta_set": np.r_[rng.choice([-2.0, 0.0, 2.0], settings.size), np.zeros(120)],
            "block": np.r_[rng.integers(1, 3, settings.size), np.ones(120)].astype(float),
            "T": 20 + 0.01 * np.arange(n) + rng.normal(0, 0.1, n),
        }
    )
    df["CL"] = 0.1 * df.alpha + 0.002 * df["T"] + rng.normal(0, 0.003, n)
    df = df.sample(frac=1.0, random_state=3).reset_index(drop=True)  # chunks mix settings
    factors = ["alpha", "beta", "block"]
    labels = tsdata.replicate_groups(df, factors)
    y, T = df.CL.to_numpy(), df["T"].to_numpy()
    merged, streamed, linked, tol, parts = _streamed_groups(
        df, factors, np.column_stack([y, T]), 37
    )
    assert _same_partition(labels, streamed)
    alone = np.bincount(labels)[labels] == 1
    assert alone[df.alpha.between(11.9, 14.1)].all()  # the sweep stands alone
    for covariates in (None, T[:, None]):
        ref = tsdata.pure_error(y, labels, covariates)
        got = (
            merged.pure_error(linked, tol)
            if covariates is not None
            else _streamed_groups(df, factors, y[:, None], 37)[0].pure_error(linked, tol)
        )
        assert got[1] == ref[1] > 0
        assert got[0] == pytest.approx(ref[0], rel=1e-9)
    # the parts as they are (replicates.CellParts: a setting in several chunks listed once
    # per chunk) give the same groups' pure error, with measured factors and with exact ones
    # alone (equal cells of two chunks: one group, not linked by touching)
    ref = tsdata.pure_error(y, labels, T[:, None])
    got = CellParts(parts).pure_error(linked, tol)
    assert got[1] == ref[1] and got[0] == pytest.approx(ref[0], rel=1e-9)
    exact = ["beta", "block"]
    _, _, linked, tol, parts = _streamed_groups(df, exact, np.column_stack([y, T]), 37)
    ref = tsdata.pure_error(y, tsdata.replicate_groups(df, exact), T[:, None])
    got = CellParts(parts).pure_error(linked, tol)
    assert not linked.any() and got[1] == ref[1] > 0 and len(parts) > 1
    assert got[0] == pytest.approx(ref[0], rel=1e-9)


def test_readback_spread_sets_the_tolerance_of_a_streamed_fit_as_in_memory():
    # measured factors only (no _set twins), a readback spread column: the in-memory and the
    # streamed fit group by the same tolerance (3 median spreads) and find the same noise
    rng = np.random.default_rng(22)
    a = np.repeat(np.linspace(-4, 20, 25), 8) + rng.normal(0, 0.01, 200)
    df = pd.DataFrame({"alpha": a, "alpha_std": rng.uniform(0.008, 0.012, 200)})
    df["CL"] = 0.1 + 0.08 * df.alpha + rng.normal(0, 0.003, 200)
    memory = ts.fit(df, "CL", terms=["1", "alpha"], weights=None)
    streamed = ts.fit(tsdata.from_frame(df).chunk({"point": 45}), "CL", terms=["1", "alpha"])
    assert memory.info["df_pure_error"] == streamed.info["df_pure_error"] == 200 - 25
    assert streamed.noise_sigma == pytest.approx(memory.noise_sigma, rel=1e-9)


def test_touching_cells_are_linked_as_a_brute_force_search_links_them():
    # clustered cells in three measured factors and one exact: every pair compared directly
    from scipy.sparse.csgraph import connected_components

    from tunnelsid.replicates import link_cells

    rng = np.random.default_rng(23)
    centres = rng.integers(0, 40, (60, 4))
    cells = np.unique(centres[rng.integers(0, 60, 400)] + rng.integers(-1, 2, (400, 4)), axis=0)
    cells[:, 3] = np.abs(cells[:, 3]) % 3  # the exact factor: 3 values
    cells = np.unique(cells, axis=0)
    linked = np.array([True, True, True, False])
    lo = hi = cells.astype(float)  # one value per cell: no chains (tolerance 100)
    got = link_cells(cells, linked, np.full(4, 100.0), lo, hi)
    d = np.abs(cells[:, None, :] - cells[None, :, :])
    touch = np.all(d[:, :, :3] <= 1, axis=2) & (d[:, :, 3] == 0)
    _, want = connected_components(touch, directed=False)
    assert _same_partition(got, want)
    assert len(np.unique(want)) < len(cells)  # some cells do link


@pytest.mark.parametrize("hash_bits", [64, 3])
def test_touching_pairs_connect_what_a_brute_force_search_connects(monkeypatch, hash_bits):
    # random cells in 1-4 factors, some exact; with 3 hash bits nearly every coarse cell
    # shares its hash with others: the collisions are found and grouped exactly
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from tunnelsid import replicates

    if hash_bits < 64:
        mix = replicates._coarse_hash
        keep = np.uint64(64 - hash_bits)
        monkeypatch.setattr(
            replicates, "_coarse_hash", lambda h, out=None: (mix(h) >> keep) << keep
        )
    rng = np.random.default_rng(24)
    for _ in range(40):
        k = int(rng.integers(1, 5))
        cells = np.unique(
            rng.integers(0, rng.integers(2, 15), (int(rng.integers(2, 300)), k)), axis=0
        )
        linked = rng.random(k) < 0.7
        i, j = replicates.touching_pairs(cells, linked)
        d = np.abs(cells[:, None, :] - cells[None, :, :])
        touch = np.all(np.where(linked, d <= 1, d == 0), axis=2)
        assert touch[i, j].all() and (i != j).all()  # every pair touches
        _, want = connected_components(touch, directed=False)
        graph = coo_matrix((np.ones(i.size), (i, j)), shape=(len(cells), len(cells)))
        _, got = connected_components(graph, directed=False)
        assert _same_partition(got, want)


@pytest.mark.parametrize("k", [5, 7])
def test_scattered_cells_in_many_factors_touch_as_a_brute_force_search_finds(k):
    # sparse cells in k measured factors (the diagonal grids pair the few rows sharing a
    # coarse cell; 7 factors step the grids without the remainder table), planted touching
    # pairs and a triple, and a dense block whose rows go to the side-2 grids
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from tunnelsid import replicates

    rng = np.random.default_rng(25 + k)
    scattered = rng.integers(0, 60, (1500, k))
    planted = scattered[:40] + rng.integers(-1, 2, (40, k))
    triple = np.vstack([scattered[50] + 1, scattered[50] - 1])  # both touch 50, not each other
    dense = rng.integers(0, 3, (200, k)) + 100
    cells = np.unique(np.vstack([scattered, planted, triple, dense]), axis=0)
    linked = np.ones(k, dtype=bool)
    i, j = replicates.touching_pairs(cells, linked)
    d = np.abs(cells[:, None, :] - cells[None, :, :])
    touch = np.all(d <= 1, axis=2)
    assert touch[i, j].all() and (i != j).all()
    _, want = connected_components(touch, directed=False)
    graph = coo_matrix((np.ones(i.size), (i, j)), shape=(len(cells), len(cells)))
    _, got = connected_components(graph, directed=False)
    assert _same_partition(got, want)
    assert np.bincount(want).max() > 100 and (np.bincount(want) == 2).sum() >= 30
