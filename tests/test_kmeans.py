"""k-means core: agreement with scikit-learn's Lloyd, exact inertia, determinism, re-seeding."""

from __future__ import annotations

import numba
import numpy as np
import pytest
from sklearn.cluster import KMeans

from anchortools.anchors import kmeans as km


def _blobs(n=6000, k=12, d=6, seed=0, spread=0.3):
    rng = np.random.default_rng(seed)
    centres = rng.normal(0, 5, (k, d))
    lab = rng.integers(0, k, n)
    return (centres[lab] + rng.normal(0, spread, (n, d))).astype(np.float32), centres


def test_lloyd_matches_sklearn_from_same_init():
    x, _ = _blobs(spread=1.5)
    rng = np.random.default_rng(1)
    init = km.kmeans_plusplus(x, 12, rng)
    ours = km.lloyd(x, init, max_iter=300, tol=0.0)
    sk = KMeans(12, init=init, n_init=1, max_iter=300, tol=0.0, algorithm="lloyd").fit(x)
    assert ours.converged
    np.testing.assert_allclose(ours.centers, sk.cluster_centers_, atol=1e-4)
    assert abs(ours.inertia - sk.inertia_) <= 1e-5 * sk.inertia_
    assert (ours.labels == sk.labels_).mean() > 0.999


def test_inertia_and_labels_are_exact_float64():
    x, _ = _blobs(n=3000, spread=2.0, seed=3)
    res = km.kmeans(x, 10, seed=0, n_init=2)
    d2 = ((x[:, None, :].astype(np.float64) - res.centers[None].astype(np.float64)) ** 2).sum(-1)
    assert np.isclose(res.inertia, d2.min(axis=1).sum(), rtol=1e-9)
    # labels are the nearest centre except within float32 rounding of a tie
    gap = d2[np.arange(len(x)), res.labels] - d2.min(axis=1)
    assert (gap <= 1e-3).all()
    # every centre is the mean of its points (Lloyd fixed point after convergence)
    assert res.converged
    for c in range(10):
        m = res.labels == c
        np.testing.assert_allclose(res.centers[c], x[m].astype(np.float64).mean(0), atol=1e-3)


def test_recovers_separated_blobs_at_least_as_well_as_sklearn():
    x, centres = _blobs(n=8000, k=15, d=8, seed=5, spread=0.2)
    res = km.kmeans(x, 15, seed=0, n_init=3)
    sk = KMeans(15, n_init=3, random_state=0).fit(x)
    assert res.inertia <= 1.001 * sk.inertia_
    # each true centre has a found centre within 0.1
    dist = np.linalg.norm(centres[:, None] - res.centers[None], axis=-1).min(axis=1)
    assert dist.max() < 0.1


def test_same_seed_bit_identical_different_seed_differs():
    x, _ = _blobs(n=5000, spread=2.5, seed=7)
    a = km.kmeans(x, 20, seed=4, n_init=2, warm_sample=2000)
    b = km.kmeans(x, 20, seed=4, n_init=2, warm_sample=2000)
    c = km.kmeans(x, 20, seed=5, n_init=2, warm_sample=2000)
    assert a.centers.tobytes() == b.centers.tobytes()
    assert a.inertia == b.inertia
    assert a.centers.tobytes() != c.centers.tobytes()


def test_threaded_passes_are_bit_identical_to_one_thread(monkeypatch):
    # enough points for several kernel calls per pass (the calls run on the thread pool)
    x, _ = _blobs(n=3 * km._CHUNK * km._TASK_CHUNKS + 123, k=10, d=5, seed=8, spread=1.5)
    init = x[np.random.default_rng(0).choice(len(x), 10, replace=False)]
    many = km.lloyd(x, init, max_iter=50, tol=0.0)
    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", 1)
    one = km.lloyd(x, init, max_iter=50, tol=0.0)
    np.testing.assert_array_equal(many.centers, one.centers)
    np.testing.assert_array_equal(many.labels, one.labels)
    assert many.inertia == one.inertia and many.n_iter == one.n_iter
    d2 = ((x[:, None, :].astype(np.float64) - many.centers[None].astype(np.float64)) ** 2).sum(-1)
    np.testing.assert_array_equal(many.labels, d2.argmin(1))
    assert np.isclose(many.inertia, d2.min(1).sum(), rtol=1e-9)


def test_empty_cluster_is_reseeded_with_farthest_point():
    x, _ = _blobs(n=2000, k=4, d=3, seed=2)
    rng = np.random.default_rng(0)
    init = km.kmeans_plusplus(x, 4, rng)
    init = np.vstack([init, np.full((1, 3), 1e4, np.float32)])  # a centre nobody picks
    res = km.lloyd(x, init, max_iter=50)
    assert res.n_reseeded >= 1
    assert np.bincount(res.labels, minlength=5).min() > 0
    assert np.abs(res.centers).max() < 100


def test_kmeans_plusplus_picks_distinct_rows():
    x, _ = _blobs(n=1000, k=5, d=4, seed=9)
    c = km.kmeans_plusplus(x, 5, np.random.default_rng(0))
    rows = {r.tobytes() for r in x}
    assert all(r.tobytes() in rows for r in c)
    assert len({r.tobytes() for r in c}) == 5


def test_has_at_least_distinct():
    rng = np.random.default_rng(0)
    x = np.repeat(rng.normal(size=(7, 4)).astype(np.float32), 50, axis=0)
    assert km.has_at_least_distinct(x, 7, rng)
    assert not km.has_at_least_distinct(x, 8, rng)
    assert not km.has_at_least_distinct(x[:5], 6, rng)


def test_too_few_points_raises():
    with pytest.raises(ValueError):
        km.kmeans(np.zeros((3, 2), np.float32), 5)
