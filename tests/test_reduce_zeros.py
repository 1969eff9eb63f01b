"""Re-reduction with wind-off zeros interpolated in time between the bracketing zeros."""

import numpy as np
import pytest
import xarray as xr

from tunnelsid.campaign import reduce_campaign
from tunnelsid.campaign.reduction import ReductionContext
from tunnelsid.errors import BadInput
from tunnelsid.reduce import Calibration, ReductionConfig

CONFIG = ReductionConfig(
    calibration=Calibration(C1=np.eye(6), C2=np.zeros((6, 21)), capacity=np.ones(6)),
    S=0.1,
    c=0.2,
    b=0.6,
)


def _raw(t0: float, t1: float) -> xr.Dataset:
    t = np.linspace(t0, t1, 11)
    return xr.Dataset({"x": ("sample", np.zeros(t.size))}, coords={"time": ("sample", t)})


def test_a_points_zero_is_the_linear_interpolation_in_time_of_the_bracketing_zeros():
    times = np.array([0.0, 100.0, 300.0])
    bridges = np.array([[0.0] * 6, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0], [3.0] * 6])
    ctx = ReductionContext(CONFIG, zero_track=(times, bridges))
    ctx.zero = bridges[0]  # the last zero seen before the point, as live
    # a point acquired from t = 40 s to 60 s: mean time 50 s, half way from zero 1 to zero 2
    np.testing.assert_allclose(ctx._zero_for(_raw(40.0, 60.0)), bridges[1] / 2)
    # between the second and third zero: t = 200 s, half way
    np.testing.assert_allclose(ctx._zero_for(_raw(190.0, 210.0)), (bridges[1] + bridges[2]) / 2)
    # after the last zero: held at the last one (no extrapolation of the drift)
    np.testing.assert_allclose(ctx._zero_for(_raw(400.0, 410.0)), bridges[2])


def test_without_a_track_the_zero_is_the_previous_one_as_live():
    ctx = ReductionContext(CONFIG)
    ctx.zero = np.arange(6.0)
    np.testing.assert_array_equal(ctx._zero_for(_raw(0.0, 1.0)), np.arange(6.0))


def test_an_unknown_zero_mode_is_bad_input(tmp_path):
    with pytest.raises(BadInput, match="zeros 'nearest'"):
        reduce_campaign(tmp_path, zeros="nearest")
