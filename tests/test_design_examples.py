"""The example design specs in designs/ build, and hold what their comments promise."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tunnelsid.design import design

DESIGNS = Path(__file__).resolve().parents[1] / "designs"


def test_mdoe_static_keeps_the_sting_limit_levels_blocks_and_check_standards():
    d = design(DESIGNS / "mdoe_static.toml")
    m = d.matrix
    assert (np.abs(m.beta[m.alpha >= 15]) <= 5 + 1e-9).all()
    assert set(m.de) <= {-10.0, -5.0, 0.0, 5.0, 10.0}
    assert m.block.nunique() == 2 and m.check_standard.sum() == 4
    assert len(m) == 16 * 2 + 4
    assert d.figures["power"]["target"] == 0.9
    assert 0.8 < d.figures["d_efficiency"] <= 1


def test_split_plot_example_changes_flap_only_between_whole_plots():
    m = design(DESIGNS / "split_plot_flap.toml").matrix
    changes = np.flatnonzero(np.diff(m.d_flap.to_numpy()))
    plot_changes = np.flatnonzero(np.diff(m.whole_plot.to_numpy()))
    assert set(changes) <= set(plot_changes)
    assert m.whole_plot.nunique() == 6


def test_ofat_example_runs_each_alpha_polar_in_sweep_order():
    m = design(DESIGNS / "ofat_polars.toml").matrix
    assert len(m) == 9 * 3 * 3
    for _, polar in m.groupby(["beta", "de"], sort=False):
        assert np.all(np.diff(polar.run_order) == 1)  # contiguous
        assert np.all(np.diff(polar.alpha) > 0)  # swept upward


def test_screening_example_is_a_resolution_iv_sixteenth_with_centre_points():
    d = design(DESIGNS / "screening_fraction.toml")
    assert d.info["resolution"] == 4
    assert len(d.matrix) == 20
    assert d.figures["df_pure_error"] == 3


@pytest.mark.parametrize("name", ["ccd_alpha_beta", "iopt_constrained"])
def test_other_examples_build(name):
    d = design(DESIGNS / f"{name}.toml")
    assert d.figures["n_runs"] >= d.figures["n_parameters"]
    if name == "iopt_constrained":
        assert (d.matrix.alpha + d.matrix.de <= 22 + 1e-9).all()
