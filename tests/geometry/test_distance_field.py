import numpy as np
import pytest
import trimesh

from drystone.geometry.distance_field import DistanceField, distance_field_from_mesh


def test_sphere_field_matches_closed_form(rng):
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    field = distance_field_from_mesh(sphere.vertices, sphere.faces, margin_m=0.3, max_nodes_per_axis=48)
    points = rng.uniform(-0.7, 0.7, size=(2000, 3))
    values, gradients = field.sample(points)
    radius = np.linalg.norm(points, axis=1)
    # Exact: |p| - r. Error: interpolation (~ spacing^2 curvature) plus the icosphere's facets.
    np.testing.assert_allclose(values, radius - 0.5, atol=0.01)
    away = radius > 0.1
    cosine = np.einsum("ij,ij->i", gradients[away], points[away] / radius[away, None])
    assert np.median(cosine) > 0.99


def test_linear_field_is_reproduced_exactly(rng):
    # Trilinear interpolation reproduces an affine function and its gradient exactly.
    n = np.array([0.3, -0.5, 0.8])
    axes = [np.linspace(0, 1, 11)] * 3
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    field = DistanceField(origin=np.zeros(3), spacing_m=0.1, values=grid @ n + 0.2)
    points = rng.uniform(0, 1, size=(500, 3))
    values, gradients = field.sample(points)
    np.testing.assert_allclose(values, points @ n + 0.2, atol=1e-5)
    np.testing.assert_allclose(gradients, np.broadcast_to(n, gradients.shape), atol=1e-5)


def test_outside_the_grid_is_a_continuous_lower_bound():
    field = DistanceField(origin=np.zeros(3), spacing_m=0.5, values=np.zeros((3, 3, 3)))
    values, gradients = field.sample(np.array([[2.0, 0.5, 0.5], [1.0, 1.0, 1.0]]))
    np.testing.assert_allclose(values, [1.0, 0.0])
    np.testing.assert_allclose(gradients[0], [1.0, 0.0, 0.0])


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="spacing_m"):
        DistanceField(origin=np.zeros(3), spacing_m=0.0, values=np.zeros((2, 2, 2)))
    field = DistanceField(origin=np.zeros(3), spacing_m=1.0, values=np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        field.sample(np.zeros(3))


def _plain_trilinear(values, base, sx, sy, t, spacing):
    """The obvious formulas (the oracle of geometry.distance_field.trilinear, which must give the
    same digits): corners, differences along x in the grid's precision, then y, then z."""
    v = values
    tx, ty, tz = t[:, 0], t[:, 1], t[:, 2]
    c000, c100, c010, c110 = v[base], v[base + sx], v[base + sy], v[base + sx + sy]
    c001, c101, c011, c111 = v[base + 1], v[base + sx + 1], v[base + sy + 1], v[base + sx + sy + 1]
    c00 = c000 + tx * (c100 - c000)
    c10 = c010 + tx * (c110 - c010)
    c01 = c001 + tx * (c101 - c001)
    c11 = c011 + tx * (c111 - c011)
    c0 = c00 + ty * (c10 - c00)
    c1 = c01 + ty * (c11 - c01)
    value = c0 + tz * (c1 - c0)
    dx0 = (c100 - c000) + ty * ((c110 - c010) - (c100 - c000))
    dx1 = (c101 - c001) + ty * ((c111 - c011) - (c101 - c001))
    gradient = np.empty((len(t), 3))
    gradient[:, 0] = dx0 + tz * (dx1 - dx0)
    gradient[:, 1] = (c10 - c00) + tz * ((c11 - c01) - (c10 - c00))
    gradient[:, 2] = c1 - c0
    gradient /= np.reshape(spacing, (-1, 1)) if np.ndim(spacing) else spacing
    return value, gradient


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("per_point", [False, True])
def test_trilinear_gives_the_plain_formulas_digits(dtype, per_point):
    from drystone.geometry.distance_field import trilinear

    rng = np.random.default_rng(5)
    values = (rng.normal(size=50_000) * rng.choice([1e-3, 1.0, 30.0], 50_000)).astype(dtype)
    count = 3000
    base = rng.integers(0, len(values) - 1200, count)
    t = rng.random((count, 3))
    t[:300] = np.round(t[:300])  # on cell faces and corners
    if per_point:  # strides and spacings per point, as for many packed fields
        sx, sy, spacing = rng.integers(100, 1000, count), rng.integers(2, 90, count), rng.uniform(0.01, 0.2, count)
    else:
        sx, sy, spacing = 1000, 40, 0.05
    value, gradient = trilinear(values, base, sx, sy, t, spacing)
    expected_value, expected_gradient = _plain_trilinear(values, base, sx, sy, t, spacing)
    assert value.dtype == expected_value.dtype == np.float64
    np.testing.assert_array_equal(value, expected_value)
    np.testing.assert_array_equal(gradient, expected_gradient)
