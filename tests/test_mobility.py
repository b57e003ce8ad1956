"""Mobility factor (nmpc_jax.mobility): definitions against numpy eigenvalues, the symmetry of
m_f about the HAA axis, the ranges, and the maximiser search."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax import kinematics, mobility
from nmpc_jax.reference import generator

jax.config.update("jax_enable_x64", True)

RF = 1
READINGS = [
    mobility.MobilityReading(v, e, "range", h, "search_box")
    for v in mobility.VOLUMES for e in mobility.ECCENTRICITIES for h in mobility.HIPS
]


@pytest.fixture(scope="module")
def default_ranges():
    return mobility.mobility_ranges(RF, mobility.MobilityReading())


def test_volume_and_eccentricity_match_numpy_eigenvalues():
    rng = np.random.default_rng(0)
    q = rng.uniform(kinematics.JOINT_LOWER[RF], kinematics.JOINT_UPPER[RF], size=(20, 3))
    jac = np.asarray(kinematics.foot_jacobian(q, RF))
    inverse_eig = np.linalg.eigvalsh(np.linalg.inv(jac @ np.swapaxes(jac, 1, 2)))
    want = {
        "eigenvalue_product": np.prod(inverse_eig, -1),
        "ellipsoid_volume": np.abs(np.linalg.det(jac)),
        "eigenvalue_ratio": inverse_eig[:, -1] / inverse_eig[:, 0],
        "axis_ratio": np.sqrt(inverse_eig[:, -1] / inverse_eig[:, 0]),
    }
    for reading in READINGS:
        volume, eccentricity = mobility.manipulability(q, RF, reading)
        np.testing.assert_allclose(volume, want[reading.volume], rtol=1e-9)
        np.testing.assert_allclose(eccentricity, want[reading.eccentricity], rtol=1e-9)


def test_hfe_hip_vector_maps_to_the_foot():
    rng = np.random.default_rng(1)
    q = rng.uniform(kinematics.JOINT_LOWER[RF], kinematics.JOINT_UPPER[RF], size=(20, 3))
    foot = kinematics.forward_kinematics(q, RF)
    from_hfe = foot - kinematics.hfe_position(q[:, 0], RF)
    np.testing.assert_allclose(mobility.foot_from_haa(from_hfe, RF, "hfe"), foot, atol=1e-12)


def test_mobility_factor_depends_only_on_distance_from_the_haa_axis(default_ranges):
    reading = mobility.MobilityReading()
    rng = np.random.default_rng(2)
    x = rng.uniform(-0.15, 0.15, 30)
    radius = rng.uniform(0.4, 0.6, 30)
    angle = rng.uniform(-0.3, 0.3, 30)  # within the HAA limits of the RF leg
    rotated = np.stack([x, radius * np.sin(angle), -radius * np.cos(angle)], -1)
    sagittal = np.stack([x, np.zeros(30), -radius], -1)
    m_rot, _, _, ok_rot = mobility.mobility_factor(rotated, RF, default_ranges, reading)
    m_sag, _, _, ok_sag = mobility.mobility_factor(sagittal, RF, default_ranges, reading)
    np.testing.assert_array_equal(ok_rot, ok_sag)
    assert np.mean(ok_sag) > 0.8
    np.testing.assert_allclose(np.asarray(m_rot)[ok_sag], np.asarray(m_sag)[ok_sag], rtol=1e-9)


def random_box_points(seed, n=2000):
    rng = np.random.default_rng(seed)
    low, high = np.array(mobility.DEFAULT_BOUNDS).T
    return rng.uniform(low, high, size=(n, 3))


def test_ranges_bracket_the_workspace_and_normalisations(default_ranges):
    # The ranges depend on V, E, hip and workspace only, not on the normalisation.
    reading = mobility.MobilityReading(normalization="minmax")
    assert float(default_ranges.volume_min) < float(default_ranges.volume_max)
    m_f, v, e, reachable = mobility.mobility_factor(random_box_points(3), RF, default_ranges,
                                                    reading)
    v, e, reachable = np.asarray(v), np.asarray(e), np.asarray(reachable)
    assert 500 < reachable.sum() < 2000
    # Off the 2 cm sampling grid the values may leave [0, 1] by a little.
    assert np.all((v[reachable] > -0.05) & (v[reachable] < 1.05))
    assert np.all(e[reachable] > -0.05)
    assert np.all(np.isneginf(np.asarray(m_f)[~reachable]))


def test_literal_reading_ranges_are_set_by_singular_configurations():
    # The text's reading: V = prod eig((J J^T)^-1) over the joint-limited workspace.  Its maximum
    # sits where the foot is folded onto the HAA axis (J singular), so V / V_bar is tiny at
    # every ordinary stance configuration.
    reading = mobility.LITERAL_READING
    q = mobility.workspace_joint_grid(RF, reading.workspace)
    volume, _ = mobility.manipulability(q, RF, reading)
    worst = q[jnp.argmax(volume)]
    foot = kinematics.forward_kinematics(worst, RF)
    assert float(jnp.hypot(foot[1], foot[2])) < 0.02
    ranges = mobility.mobility_ranges(RF, reading)
    _, v, e, ok = mobility.mobility_factor(jnp.asarray(mobility.PAPER_HIP_TO_FOOT), RF, ranges,
                                           reading)
    assert bool(ok) and float(v) < 1e-3 and float(e) < 1e-3


def test_maximiser_beats_every_sampled_reachable_point(default_ranges):
    reading = mobility.MobilityReading()
    best = mobility.maximize_mobility(RF, reading, default_ranges, resolution=0.02)
    assert float(best.hip_to_foot[1]) == 0.0
    m_f, _, _, reachable = mobility.mobility_factor(random_box_points(4), RF, default_ranges,
                                                    reading)
    assert np.sum(reachable) > 500
    assert float(best.value) >= float(np.max(m_f)) - 1e-9
    np.testing.assert_allclose(best.value, best.volume - 4.0 * best.eccentricity, rtol=1e-12)


def test_paper_reference_stays_the_generator_default():
    params = generator.generator_params()
    np.testing.assert_allclose(params.hip_to_foot_ref,
                               np.tile(mobility.PAPER_HIP_TO_FOOT, (4, 1)))


def test_bad_reading_raises_value_error():
    with pytest.raises(ValueError, match="reading.volume must be one of"):
        mobility.manipulability(jnp.zeros(3), RF, mobility.MobilityReading(volume="det"))
    with pytest.raises(ValueError, match="reading.workspace must be one of"):
        mobility.mobility_ranges(RF, mobility.MobilityReading(workspace="everything"))
    with pytest.raises(ValueError, match=r"hip_to_foot must have shape \(\.\.\., 3\)"):
        mobility.mobility_factor(jnp.zeros(2), RF, None, mobility.MobilityReading())
