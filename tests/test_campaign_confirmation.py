"""Confirmation points in a campaign: planned over the region, randomised into the run order,
journalled with origin "confirmation", marked in the dataset, never fitted, kept across a
SIGKILL and resume."""

from __future__ import annotations

import os
import random
import signal

import numpy as np
import pandas as pd
import pytest
from conftest import fast_rig_text
from test_campaign import (
    _campaign_child,
    _wait_for_progress,
    fast_rig,
    steps_table,
    write_campaign,
)

import tunnelsid as ts
from tunnelsid.campaign import load_campaign, run_campaign
from tunnelsid.campaign.plan import load_test_matrix, with_confirmation
from tunnelsid.errors import BadInput

#: An I-optimal design for a quadratic: it tests few distinct levels of each factor.
DESIGN = (
    'kind = "i-optimal"\nmodel = "quadratic"\nruns = 10\nseed = 3\n'
    "[design.factors.alpha]\nrange = [-4.0, 16.0]\n"
    "[design.factors.beta]\nrange = [-6.0, 6.0]\n"
)


def confirmation_campaign(tmp_path, conf="points = 5\nseed = 2", **sections):
    body = {
        "design": DESIGN,
        "zeros": "every = 0",
        "tares": "alpha = [-4.0, 12.0]",
        "confirmation": conf,
        **sections,
    }
    return write_campaign(tmp_path, **body)


def planned_confirmation(path) -> pd.DataFrame:
    cfg = load_campaign(path)
    matrix, factors, design = load_test_matrix(cfg)
    n = cfg.confirmation.count(len(matrix))
    out = with_confirmation(matrix, factors, design, n, cfg.confirmation.seed)
    return out[out.confirmation == 1].reset_index(drop=True)


def test_confirmation_points_are_spread_between_the_levels_and_randomised_into_the_run(tmp_path):
    path = confirmation_campaign(
        tmp_path, live="every = 5\nresponses = ['CL']\nmodel = 'quadratic'"
    )
    out = tmp_path / "out"
    result = run_campaign(path, out, rig=fast_rig(), progress=False)
    ds = ts.load(out)
    assert ds.sizes["point"] == 10 + 5
    conf = ds.confirmation.values == 1
    assert conf.sum() == 5
    # inside the region and off the levels the design tests
    a, b = ds.alpha_set.values[conf], ds.beta_set.values[conf]
    assert np.all((a >= -4) & (a <= 16) & (b >= -6) & (b <= 6))
    design_alpha = set(np.round(ds.alpha_set.values[~conf], 9))
    assert not set(np.round(a, 9)) & design_alpha
    # spread: a Sobol cover puts them in different alpha quintiles of the range
    assert len(set(np.floor((a + 4) / 4).astype(int))) >= 4
    # randomised into the run order, not appended: some design run follows a confirmation one
    order = ds.run_order.values
    assert order[conf].min() < order[~conf].max()
    # the journal says what each step is, and the same points are planned again from the file
    steps = steps_table(out)
    data = steps[steps.kind == "data"]
    assert (data.origin == "confirmation").sum() == 5
    planned = planned_confirmation(path)
    np.testing.assert_allclose(np.sort(a), np.sort(planned.alpha.to_numpy()), atol=1e-9)
    # points.csv carries the column, and the dataset says what it means
    csv = ts.load(out / "points.csv")
    assert csv.confirmation.values.tolist() == ds.confirmation.values.tolist()
    assert "held out" in ds.confirmation.attrs["long_name"]
    assert ds.confirmation.attrs["role"] == "label"
    # the live model is fitted to the 10 design points and judged on the 5 held out
    live = result.live[-1]
    assert live["n_points"] == 15 and live["n_confirmation"] == 5
    assert live["models"]["CL"]["n_points"] == 10
    assert live["models"]["CL"]["confirmation"]["n"] == 5


def test_confirmation_fraction_counts_the_design_runs(tmp_path):
    path = confirmation_campaign(tmp_path, conf="fraction = 0.25\nseed = 4")
    assert len(planned_confirmation(path)) == round(0.25 * 10)


@pytest.mark.parametrize(
    "conf, field",
    [
        ("points = 3\nfraction = 0.2", "confirmation"),
        ("fraction = 1.5", "confirmation.fraction"),
        ("points = -1", "confirmation.points"),
        ("number = 3", "confirmation.number"),
    ],
)
def test_bad_confirmation_settings_name_the_field(tmp_path, conf, field):
    path = confirmation_campaign(tmp_path, conf=conf)
    with pytest.raises(BadInput, match=field.replace(".", r"\.")):
        load_campaign(path)


@pytest.mark.slow
def test_a_killed_and_resumed_campaign_keeps_its_confirmation_set(tmp_path):
    """SIGKILL the runner twice at random instants and resume: the confirmation points taken
    are exactly the ones planned from the campaign file, each once, all held out."""
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    campaign = confirmation_campaign(tmp_path, conf="points = 4\nseed = 7")
    rig = tmp_path / "fast.toml"
    rig.write_text(fast_rig_text(), encoding="utf-8")
    out = tmp_path / "out"
    rng = random.Random(5)
    kills = 0
    for attempt in range(6):
        proc = ctx.Process(
            target=_campaign_child, args=(str(campaign), str(out), str(rig), attempt > 0)
        )
        proc.start()
        if attempt < 2:
            _wait_for_progress(out, rng.randint(5, 40), proc)
            if proc.is_alive():
                os.kill(proc.pid, signal.SIGKILL)
                kills += 1
        proc.join(timeout=120)
        assert proc.exitcode in (0, -signal.SIGKILL)
        if proc.exitcode == 0 and attempt >= 2:
            break
    else:
        pytest.fail("the campaign did not finish after the kills")
    assert kills >= 1
    ds = ts.load(out)
    conf = ds.confirmation.values == 1
    planned = planned_confirmation(campaign)
    assert conf.sum() == len(planned) == 4
    taken = pd.DataFrame({"alpha": ds.alpha_set.values[conf], "beta": ds.beta_set.values[conf]})
    taken = taken.sort_values("alpha").reset_index(drop=True)
    expect = planned[["alpha", "beta"]].sort_values("alpha").reset_index(drop=True)
    np.testing.assert_allclose(taken.to_numpy(), expect.to_numpy(), atol=1e-9)
    assert sorted(ds.matrix_point.values[conf].tolist()) == sorted(planned.point.tolist())
    steps = steps_table(out)
    held = steps[(steps.kind == "data") & (steps.origin == "confirmation")]
    assert len(held) == 4 and (held.acquisitions == 1).all()
