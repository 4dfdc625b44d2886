import numpy as np

from btfbench.data.container import BTF
from btfbench.data.directions import ubo2003
from btfbench.experiments.analysis import biquadratic_slice_error, energy_series, pareto_front, ring_discontinuity


def test_pareto_front():
    cost = np.array([1, 2, 3, 1.5, 4])
    err = np.array([5, 3, 1, 6, 1])
    assert pareto_front(cost, err).tolist() == [True, True, True, False, False]


def _reciprocal_btf():
    s = ubo2003()
    # Y(v, l) = (l.z * v.z) is symmetric, so E_l == E_v.
    y = np.outer(s.vectors[:, 2], s.vectors[:, 2]).astype(np.float32)
    data = np.repeat(y[:, :, None, None, None], 3, axis=4) * np.ones((1, 1, 2, 2, 1), np.float32)
    return BTF(data=data, view_sampling=s, light_sampling=s)


def test_energy_series_symmetric_for_reciprocal_data():
    btf = _reciprocal_btf()
    e_l, e_v = energy_series(btf, 0, 0)
    np.testing.assert_allclose(e_l, e_v, rtol=1e-5)
    assert ring_discontinuity(e_l, btf.light_sampling) < 1e-6  # constant within each ring


def test_biquadratic_exact_on_biquadratic_data():
    s = ubo2003()
    u, v = s.vectors[:, 0], s.vectors[:, 1]
    y = (0.3 + 0.2 * u - 0.1 * v * v).astype(np.float32)
    data = np.broadcast_to(y[None, :, None, None, None], (81, 81, 2, 2, 3)).copy()
    btf = BTF(data=data, view_sampling=s, light_sampling=s)
    assert biquadratic_slice_error(btf, "reflectance_field") < 1e-6
    assert biquadratic_slice_error(btf, "light_field") < 1e-6
