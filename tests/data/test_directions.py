import numpy as np
import pytest

from btfbench.data.directions import from_vectors, get_sampling, nearest4, sph_to_vec, ubo2003, ubo2014, vec_to_sph


def test_ubo2003_counts_and_rings():
    s = ubo2003()
    assert len(s) == 81
    assert list(s.ring_counts) == [1, 6, 12, 18, 20, 24]
    for r, (t, n) in enumerate(zip([0, 15, 30, 45, 60, 75], [1, 6, 12, 18, 20, 24])):
        sel = s.ring_index() == r
        assert np.all(s.theta[sel] == t)
        np.testing.assert_allclose(np.sort(s.phi[sel]), np.arange(n) * 360.0 / n)


def test_ubo2014_counts_and_offsets():
    s = ubo2014()
    assert len(s) == 151
    sel = s.ring_index() == 1
    np.testing.assert_allclose(s.phi[sel], 15 + np.arange(6) * 60.0)
    sel = s.ring_index() == 6
    np.testing.assert_allclose(s.phi[sel][:2], [7.5, 27.5])


@pytest.mark.parametrize("name", ["ubo2003", "ubo2014"])
def test_unit_norms_and_round_trip(name):
    s = get_sampling(name)
    np.testing.assert_allclose(np.linalg.norm(s.vectors, axis=1), 1.0, atol=1e-12)
    assert np.all(s.vectors[:, 2] > 0)
    theta, phi = vec_to_sph(s.vectors)
    np.testing.assert_allclose(theta, s.theta, atol=1e-9)
    np.testing.assert_allclose(phi, s.phi, atol=1e-9)


def test_sph_round_trip_random(rng):
    theta = rng.uniform(0.1, 89.9, 500)
    phi = rng.uniform(0, 359.9, 500)
    t2, p2 = vec_to_sph(sph_to_vec(theta, phi))
    np.testing.assert_allclose(t2, theta, atol=1e-9)
    np.testing.assert_allclose(p2, phi, atol=1e-9)


def test_frame_convention():
    np.testing.assert_allclose(sph_to_vec(0, 0), [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(sph_to_vec(90, 90), [0, 1, 0], atol=1e-15)


def test_nearest4_at_measured_directions_is_exact():
    s = ubo2003()
    ids, w = nearest4(s, s.vectors)
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-12)
    # The measured direction itself carries (all of) the weight.
    for i in range(len(s)):
        assert pytest.approx(w[i][ids[i] == i].sum(), abs=1e-9) == 1.0


def test_nearest4_weights_sum_to_one_everywhere(rng):
    for s in (ubo2003(), ubo2014()):
        v = rng.normal(size=(2000, 3))
        v[:, 2] = np.abs(v[:, 2])
        ids, w = nearest4(s, v)
        np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-12)
        assert np.all(w >= -1e-15)
        assert ids.min() >= 0 and ids.max() < len(s)


def test_nearest4_bilinear_midpoint():
    s = ubo2003()
    # theta 22.5 between rings 15 and 30, phi 30: ring 1 has 60-degree steps (30 is midway), ring 2 30-degree.
    ids, w = nearest4(s, sph_to_vec(22.5, 30.0))
    pairs = {(int(i), round(float(x), 6)) for i, x in zip(ids, w) if x > 1e-9}
    r15 = {s.find(15, 0), s.find(15, 60)}
    r30 = {s.find(30, 30)}
    assert {i for i, _ in pairs} == r15 | r30
    assert sum(x for i, x in pairs if i in r15) == pytest.approx(0.5)


def test_nearest4_beyond_last_ring_and_pole():
    s = ubo2003()
    ids, w = nearest4(s, sph_to_vec(85.0, 0.0))
    assert w[ids == s.find(75, 0)].sum() == pytest.approx(1.0)
    ids, w = nearest4(s, sph_to_vec(5.0, 123.0))
    assert w[ids == 0].sum() == pytest.approx(2.0 / 3.0)


def test_nearest4_non_ring(rng):
    v = rng.normal(size=(30, 3))
    v[:, 2] = np.abs(v[:, 2]) + 0.1
    s = from_vectors(v)
    ids, w = nearest4(s, s.vectors)
    np.testing.assert_allclose(w.sum(-1), 1.0)
    assert np.all(ids[:, 0] == np.arange(30))


def test_nearest_direction():
    s = ubo2003()
    assert s.nearest(44.0, 1.0) == s.find(45, 0)
    assert s.theta[s.nearest(45, 90)] == 45
