import numpy as np

from warpface.geometry import border_vertices, ring_average


def test_ring_average_takes_each_vertex_to_its_one_ring_mean():
    # two triangles sharing edge 1-2, and vertex 4 on no triangle
    tris = np.array([[0, 1, 2], [1, 3, 2]])
    R = ring_average(tris, 5)
    assert R.shape == (5, 5)
    np.testing.assert_allclose(np.asarray(R.sum(1)).ravel(), 1.0)
    v = np.array([[1.0, 0.0], [2.0, 0.0], [4.0, 1.0], [8.0, 0.0], [5.0, 5.0]])
    got = R @ v
    np.testing.assert_allclose(got[0], (v[1] + v[2]) / 2)              # 0's ring: 1, 2
    np.testing.assert_allclose(got[1], (v[0] + v[2] + v[3]) / 3)       # 1's ring: 0, 2, 3 (the shared edge once)
    np.testing.assert_allclose(got[3], (v[1] + v[2]) / 2)
    np.testing.assert_allclose(got[4], v[4])                           # alone: keeps its value
    np.testing.assert_allclose(R @ np.ones(5), 1.0)


def test_border_vertices_are_those_of_edges_that_bound_one_triangle():
    # a fan of four triangles around vertex 0 (closed: no border at its centre), and vertex 5 on no triangle
    fan = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
    np.testing.assert_array_equal(border_vertices(fan, 6), [False, True, True, True, True, False])
    # two triangles sharing edge 1-2: every vertex lies on the open border
    assert border_vertices(np.array([[0, 1, 2], [1, 3, 2]]), 4).all()
