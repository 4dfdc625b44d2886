"""Directions, hemisphere samplings and the 4-nearest interpolation weights.

Frame convention used everywhere in btfbench: the local tangent frame of the surface, x and y in the
tangent plane, **z = surface normal**; light and view directions are unit vectors pointing **away from**
the surface.  Polar angle theta is measured from +z, azimuth phi from +x towards +y, both in degrees at
the API boundary (the measured data sets name their directions in degrees).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Sampling",
    "sph_to_vec",
    "vec_to_sph",
    "ubo2003",
    "ubo2014",
    "from_vectors",
    "get_sampling",
    "SAMPLINGS",
    "nearest4",
]


def sph_to_vec(theta_deg, phi_deg) -> np.ndarray:
    """Unit vectors ``[..., 3]`` from polar ``theta`` and azimuth ``phi`` in degrees (z = normal)."""
    theta = np.deg2rad(np.asarray(theta_deg, dtype=np.float64))
    phi = np.deg2rad(np.asarray(phi_deg, dtype=np.float64))
    sin_t = np.sin(theta)
    return np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), np.cos(theta)], axis=-1)


def vec_to_sph(vectors) -> tuple[np.ndarray, np.ndarray]:
    """``(theta, phi)`` in degrees of vectors ``[..., 3]`` (normalised first); phi in [0, 360).

    At the pole (theta = 0) phi is 0 by definition.
    """
    v = np.asarray(vectors, dtype=np.float64)
    norm = np.linalg.norm(v, axis=-1)
    if np.any(norm == 0):
        raise ValueError("zero-length direction vector")
    z = np.clip(v[..., 2] / norm, -1.0, 1.0)
    theta = np.rad2deg(np.arccos(z))
    phi = np.rad2deg(np.arctan2(v[..., 1], v[..., 0])) % 360.0
    rho = np.hypot(v[..., 0], v[..., 1]) / norm
    phi = np.where(rho < 1e-12, 0.0, phi)
    # Values like 359.9999999 are 0 after rounding to the data sets' integer degrees.
    phi = np.where(phi >= 360.0 - 1e-9, 0.0, phi)
    return theta, phi


@dataclass(frozen=True)
class Sampling:
    """A set of directions on the upper hemisphere.

    ``theta``, ``phi``: ``[N]`` degrees; ``vectors``: ``[N, 3]`` unit vectors (tangent frame, z = normal).
    Ring samplings (Bonn UBO2003/UBO2014) also carry ``ring_theta`` ``[R]``, ``ring_counts`` ``[R]`` and
    ``ring_offsets`` ``[R]`` (degrees): ring ``r`` holds ``ring_counts[r]`` directions at
    ``phi = ring_offsets[r] + k * 360 / ring_counts[r]``, stored consecutively, rings in increasing theta.
    Arbitrary sets (an RTI ``.lp`` list) have ``ring_theta = None``.
    """

    name: str
    theta: np.ndarray
    phi: np.ndarray
    ring_theta: np.ndarray | None = None
    ring_counts: np.ndarray | None = None
    ring_offsets: np.ndarray | None = None
    vectors: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "theta", np.asarray(self.theta, dtype=np.float64))
        object.__setattr__(self, "phi", np.asarray(self.phi, dtype=np.float64))
        object.__setattr__(self, "vectors", sph_to_vec(self.theta, self.phi))

    def __len__(self) -> int:
        return int(self.theta.shape[0])

    @property
    def is_ring(self) -> bool:
        return self.ring_theta is not None

    @property
    def ring_starts(self) -> np.ndarray:
        """Index of the first direction of each ring, ``[R]``."""
        if self.ring_counts is None:
            raise ValueError(f"sampling {self.name!r} has no ring structure")
        return np.concatenate([[0], np.cumsum(self.ring_counts)[:-1]]).astype(np.int64)

    def ring_index(self) -> np.ndarray:
        """Ring number of each direction ``[N]`` (for ring samplings) ."""
        if self.ring_counts is None:
            raise ValueError(f"sampling {self.name!r} has no ring structure")
        return np.repeat(np.arange(len(self.ring_counts)), self.ring_counts)

    def find(self, theta_deg: float, phi_deg: float, tol: float = 0.51) -> int:
        """Index of the direction at ``(theta, phi)`` within ``tol`` degrees (raises ``KeyError``)."""
        target = sph_to_vec(theta_deg, phi_deg)
        ang = np.rad2deg(np.arccos(np.clip(self.vectors @ target, -1.0, 1.0)))
        i = int(np.argmin(ang))
        if ang[i] > tol:
            raise KeyError(f"no direction of sampling {self.name!r} at theta={theta_deg}, phi={phi_deg}")
        return i

    def nearest(self, theta_deg: float, phi_deg: float) -> int:
        """Index of the direction angularly closest to ``(theta, phi)``."""
        return int(np.argmax(self.vectors @ sph_to_vec(theta_deg, phi_deg)))

    def to_json(self) -> dict:
        out = {"name": self.name}
        if self.is_ring and self.name in SAMPLINGS:
            return out
        out["theta"] = self.theta.tolist()
        out["phi"] = self.phi.tolist()
        if self.is_ring:
            out["ring_theta"] = np.asarray(self.ring_theta).tolist()
            out["ring_counts"] = np.asarray(self.ring_counts).tolist()
            out["ring_offsets"] = np.asarray(self.ring_offsets).tolist()
        return out

    @staticmethod
    def from_json(obj: dict) -> "Sampling":
        if "theta" not in obj:
            return get_sampling(obj["name"])
        return Sampling(
            name=obj["name"],
            theta=obj["theta"],
            phi=obj["phi"],
            ring_theta=None if obj.get("ring_theta") is None else np.asarray(obj["ring_theta"], float),
            ring_counts=None if obj.get("ring_counts") is None else np.asarray(obj["ring_counts"], int),
            ring_offsets=None if obj.get("ring_offsets") is None else np.asarray(obj["ring_offsets"], float),
        )


def _ring_sampling(name, ring_theta, ring_counts, ring_offsets) -> Sampling:
    theta, phi = [], []
    for t, n, off in zip(ring_theta, ring_counts, ring_offsets):
        for k in range(n):
            theta.append(t)
            phi.append((off + k * 360.0 / n) % 360.0)
    return Sampling(
        name=name,
        theta=np.array(theta),
        phi=np.array(phi),
        ring_theta=np.asarray(ring_theta, dtype=np.float64),
        ring_counts=np.asarray(ring_counts, dtype=np.int64),
        ring_offsets=np.asarray(ring_offsets, dtype=np.float64),
    )


def ubo2003() -> Sampling:
    """Bonn UBO2003 / ATRIUM hemisphere: 81 directions, rings theta = 0..75 deg with 1, 6, 12, 18, 20, 24 azimuths."""
    return _ring_sampling("ubo2003", [0, 15, 30, 45, 60, 75], [1, 6, 12, 18, 20, 24], [0, 0, 0, 0, 0, 0])


def ubo2014() -> Sampling:
    """Bonn UBO2014 dome: 151 directions on 10 rings, some rings rotated by half a step (offsets in degrees)."""
    return _ring_sampling(
        "ubo2014",
        [0, 11, 23.5, 30, 37.5, 45, 52.5, 60, 67.5, 75],
        [1, 6, 12, 12, 12, 18, 18, 24, 24, 24],
        [0, 15, 0, 15, 0, 0, 7.5, 0, 7.5, 0],
    )


SAMPLINGS = {"ubo2003": ubo2003, "ubo2014": ubo2014}


def get_sampling(name: str) -> Sampling:
    try:
        return SAMPLINGS[name]()
    except KeyError:
        raise ValueError(f"unknown sampling {name!r}; known: {sorted(SAMPLINGS)}") from None


def from_vectors(vectors, name: str = "custom") -> Sampling:
    """An arbitrary direction set (e.g. RTI lights) from ``[N, 3]`` vectors (normalised here)."""
    v = np.asarray(vectors, dtype=np.float64)
    theta, phi = vec_to_sph(v)
    return Sampling(name=name, theta=theta, phi=phi)


def nearest4(sampling: Sampling, vectors) -> tuple[np.ndarray, np.ndarray]:
    """The 4 nearest measured directions and their interpolation weights (paper 5.4, eq. 3).

    ``vectors``: ``[..., 3]`` directions in the tangent frame (need not be unit; z < 0 is folded onto the
    horizon).  Returns ``ids`` ``[..., 4]`` (int64) and ``weights`` ``[..., 4]`` (float64) summing to 1.

    Ring samplings: theta is bracketed by the two closest measured rings (below the first ring or above the
    last one the nearest ring is used alone), and in each ring phi by its two closest azimuths; the weights
    are bilinear in (theta, phi) on this non-uniform grid.  The single-sample pole ring contributes its one
    id twice.  Non-ring sets (RTI) use the 4 angularly nearest directions with inverse-angle weights.
    """
    v = np.asarray(vectors, dtype=np.float64)
    shape = v.shape[:-1]
    v = v.reshape(-1, 3)
    v = v.copy()
    v[:, 2] = np.maximum(v[:, 2], 0.0)
    theta, phi = vec_to_sph(v)
    if not sampling.is_ring:
        cosang = np.clip(v / np.linalg.norm(v, axis=1, keepdims=True) @ sampling.vectors.T, -1, 1)
        ang = np.arccos(cosang)
        k = min(4, len(sampling))
        ids = np.argsort(ang, axis=1, kind="stable")[:, :k]
        a = np.take_along_axis(ang, ids, axis=1)
        inv = 1.0 / np.maximum(a, 1e-9)
        exact = a[:, :1] < 1e-9
        w = np.where(exact, (np.arange(k) == 0).astype(float), inv / inv.sum(axis=1, keepdims=True))
        if k < 4:
            ids = np.concatenate([ids, np.repeat(ids[:, :1], 4 - k, axis=1)], axis=1)
            w = np.concatenate([w, np.zeros((w.shape[0], 4 - k))], axis=1)
        return ids.reshape(shape + (4,)), w.reshape(shape + (4,))

    rt = np.asarray(sampling.ring_theta)
    counts = np.asarray(sampling.ring_counts)
    offsets = np.asarray(sampling.ring_offsets)
    starts = sampling.ring_starts
    r_hi = np.clip(np.searchsorted(rt, theta, side="right"), 1, len(rt) - 1)
    r_lo = r_hi - 1
    t = (theta - rt[r_lo]) / (rt[r_hi] - rt[r_lo])
    t = np.clip(t, 0.0, 1.0)

    def ring_pair(r):
        n = counts[r]
        step = 360.0 / n
        rel = ((phi - offsets[r]) % 360.0) / step
        k0 = np.floor(rel).astype(np.int64) % n
        s = rel - np.floor(rel)
        k1 = (k0 + 1) % n
        s = np.where(n == 1, 0.0, s)
        return starts[r] + k0, starts[r] + k1, s

    a0, a1, s_lo = ring_pair(r_lo)
    b0, b1, s_hi = ring_pair(r_hi)
    ids = np.stack([a0, a1, b0, b1], axis=1)
    w = np.stack([(1 - t) * (1 - s_lo), (1 - t) * s_lo, t * (1 - s_hi), t * s_hi], axis=1)
    return ids.reshape(shape + (4,)), w.reshape(shape + (4,))
