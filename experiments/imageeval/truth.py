"""Truth frames of the evaluation protocol: the generator's own rendering, or a held-out measured image.

* **Synthetic** data (a clean :mod:`btfbench.data.synthetic` rendering whose meta records the material, texel
  count and seed): the material is regenerated from that provenance and every pixel is rendered by the
  generator at that pixel's exact tangent-frame view and light
  (:class:`btfbench.data.synthetic.pointwise.PointwiseRenderer` for the heightfield materials: masking along
  the view ray, cast shadows towards the light, the material's BRDF; ``albedo * l_z`` for ``flat``; the
  Lafortune lobes for ``lafortune``).  The exact values at the texels of the frame's texel stencil are blended
  with the stencil's weights, the same filter and tiling the renders use.
* **Path-traced** data (a clean rendering of ``yarn_twill``, ``yarn_plain`` or ``yarn_knit`` whose meta records its
  ``pathtrace`` provenance): the frames are orthographic planes only (:data:`PATHTRACED_SCENES`), and the truth of
  a frame is the path tracer (:mod:`btfbench.data.synthetic.pathtrace`) rendering the tile again at the frame's
  exact view and light, with the recorded geometry, path settings (spp included) and seed, its paths drawn from
  stream :func:`truth_stream` (independent of the stored views' streams), then filtered like the renders
  (:class:`PathTracedTruth`).  It needs Mitsuba (``btfbench[mitsuba]``).
* **Measured** data (everything else, measured-like synthetic captures and the per-view ``klobe`` material
  included): a plane frame at a held-out (view, light) pair shows the measured image, filtered the same way.

Per-pixel directions come from the frame's G-buffer (the GL one when the renders use GL, so coverage and uv
match pixel for pixel), computed as :func:`btfbench.gpu.reference.shade` does: tangent frame from the
interpolated normal and tangent, view folded above the horizon.
"""

from __future__ import annotations

from dataclasses import fields

import numpy as np

from btfbench.data.synthetic import DEPTH_MATERIALS, PATH_TRACED_MATERIALS
from btfbench.data.synthetic.mitsuba_backend import MeshIntersector, variant_record
from btfbench.data.synthetic.pathtrace import PathSettings, PathTracer
from btfbench.data.synthetic.pathtraced import YARN_OF, geometry_hash, renderer_hash
from btfbench.data.synthetic.pointwise import PointwiseRenderer
from btfbench.data.synthetic.render import HeightfieldRenderer, RenderSettings
from btfbench.data.synthetic.surfaces import surface
from btfbench.data.synthetic.yarns import yarn_geometry
from btfbench.gpu.reference import texel_stencil as renderer_stencil

__all__ = ["truth_kind", "RENDERED_KINDS", "PATHTRACED_SCENES", "pixel_directions", "texel_stencil",
           "SyntheticTruth", "PathTracedTruth", "truth_stream", "measured_truth"]

#: Synthetic materials whose truth the generator renders at any direction.
ANY_DIRECTION = DEPTH_MATERIALS + ("flat", "lafortune")

#: Truth kinds rendered at the frames' own (off-grid) directions: nothing is held out of the fits.
RENDERED_KINDS = ("synthetic", "pathtraced")

#: The scenes of path-traced data's frames: the orthographic plane, where every pixel shares one view and one
#: light, so one path-traced pass of the tile is the frame's truth (a curved frame would need one pass per pixel).
PATHTRACED_SCENES = ("plane",)

#: Path-tracer streams of the truth frames: frame ``i`` draws its paths from stream ``TRUTH_STREAM + i`` (the
#: stored views use streams ``0 .. V - 1``).
TRUTH_STREAM = 1 << 20


def truth_kind(btf) -> str:
    """``"synthetic"`` when ``btf`` is a clean synthetic rendering of a material the generator renders at any
    direction, ``"pathtraced"`` when it is a clean rendering of a path-traced material with its ``pathtrace``
    provenance, both at their full texel count; otherwise ``"measured"``."""
    meta = btf.meta or {}
    clean = (meta.get("generator") == "btfbench.data.synthetic" and "measured" not in meta
             and (btf.height, btf.width) == (int(meta.get("texels", -1)),) * 2)
    if clean and meta.get("material") in ANY_DIRECTION:
        return "synthetic"
    if clean and meta.get("material") in PATH_TRACED_MATERIALS and isinstance(meta.get("pathtrace"), dict):
        return "pathtraced"
    return "measured"


def truth_stream(frame) -> int:
    """The path-tracer stream (``view_index`` of :meth:`PathTracer.render_view`) of ``frame``'s truth."""
    return TRUTH_STREAM + int(frame.index)


def texel_stencil(uv, tiling, texels: tuple[int, int], filter: str):
    """``(rows, cols, weights)`` ``[P, K]`` of the renderers' texel filter
    (:func:`btfbench.gpu.reference.texel_stencil`; ``tiling`` one number or ``(along u, along v)``)."""
    return renderer_stencil(uv, tiling, texels, None, filter)


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def pixel_directions(gbuffer: dict, camera, light):
    """Tangent-frame ``(view [P, 3], light [P, 3], uv [P, 2])`` of the covered pixels of ``gbuffer`` (in
    ``gbuffer["mask"]`` order) for a directional ``light`` (:class:`btfbench.gpu.scene.Light`)."""
    mask = gbuffer["mask"]
    pos = np.asarray(gbuffer["position"], np.float64)[mask]
    n = _unit(np.asarray(gbuffer["normal"], np.float64)[mask])
    t = np.asarray(gbuffer["tangent"], np.float64)[mask]
    t = _unit(t - n * np.sum(n * t, -1, keepdims=True))
    tbn = np.stack([t, np.cross(n, t), n], axis=1)                       # rows T, B, N: world -> tangent
    v_world = np.broadcast_to(camera.direction, pos.shape) if gbuffer.get("orthographic") else _unit(camera.eye - pos)
    v = np.einsum("pij,pj->pi", tbn, v_world)
    v[:, 2] = np.maximum(v[:, 2], 0.0)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    v = np.where(norm > 1e-8, v / np.maximum(norm, 1e-300), [0.0, 0.0, 1.0])
    xyzw, _ = light.packed()
    l_world = _unit(xyzw[:3] - pos) if xyzw[3] > 0.5 else np.broadcast_to(xyzw[:3], pos.shape)
    l = np.einsum("pij,pj->pi", tbn, l_world)
    return v, l, np.asarray(gbuffer["uv"], np.float64)[mask]


class SyntheticTruth:
    """The generator's truth frames of a clean synthetic BTF (see the module docstring).

    ``btf``: a :class:`btfbench.data.container.BTF` with :func:`truth_kind` ``"synthetic"``.  Raises
    ``ValueError`` naming the data when its provenance is incomplete or regenerates another material.
    """

    def __init__(self, btf):
        meta = btf.meta or {}
        if truth_kind(btf) != "synthetic":
            raise ValueError(f"{btf.name}: not a clean synthetic rendering the generator can render at any direction")
        self.material, self.texels, self.seed = meta["material"], int(meta["texels"]), int(meta.get("seed", 0))
        self.shape = (btf.height, btf.width)
        self.renderer = None
        stored = btf.truth or {}
        if self.material in DEPTH_MATERIALS or self.material == "flat":
            surf = surface(self.material, self.texels, self.seed)
            if "height" in stored and not np.allclose(np.asarray(stored["height"]), surf.height, atol=1e-3):
                raise ValueError(f"{btf.name}: its stored heightfield is not that of {self.material} seed {self.seed} "
                                 f"at {self.texels}^2 (provenance does not regenerate it)")
            self.albedo = surf.albedo
            if self.material != "flat":
                known = RenderSettings.__dataclass_fields__
                settings = RenderSettings(**{k: v for k, v in (meta.get("render_settings") or {}).items()
                                             if k in known})
                self.renderer = PointwiseRenderer(surf, settings, btf.light_sampling)
        else:  # lafortune: the known per-texel parameters
            for key in ("rho_d", "lobes", "colour"):
                if key not in stored:
                    raise ValueError(f"{btf.name}: lafortune truth {key!r} missing from the data's truth arrays")
            self.rho_d = np.asarray(stored["rho_d"], np.float64)[..., 0]
            self.lobes = np.asarray(stored["lobes"], np.float64)
            self.colour = np.asarray(stored["colour"], np.float64)

    def texel_values(self, rows, cols, views, lights) -> np.ndarray:
        """Linear RGB ``[P, 3]`` at texels ``rows, cols`` ``[P]`` for unit tangent ``views``, ``lights`` ``[P, 3]``."""
        if self.renderer is not None:
            return self.renderer.radiance(cols.astype(np.float64), rows.astype(np.float64), views, lights)
        cos_l = np.maximum(lights[:, 2], 0.0)
        if self.material == "flat":
            return (self.albedo[rows, cols] * cos_l[:, None]).astype(np.float32)
        lobes = self.lobes[rows, cols]                                    # [P, k, 5]
        d = np.einsum("pkc,pc->pk", lobes[..., 1:4], lights * views).clip(0, None)
        y = (self.rho_d[rows, cols] + (lobes[..., 0] * d ** lobes[..., 4]).sum(-1)) * cos_l
        return (y[:, None] * self.colour[rows, cols]).astype(np.float32)

    def render(self, frame, gbuffer: dict) -> np.ndarray:
        """The truth ``[S, S, 3]`` float32 linear of ``frame`` on ``gbuffer`` (0 outside its mask)."""
        mask = gbuffer["mask"]
        out = np.zeros(mask.shape + (3,), np.float32)
        if not mask.any():
            return out
        light = frame.lights[0]
        v, l, uv = pixel_directions(gbuffer, frame.camera, light)
        rows, cols, weights = texel_stencil(uv, frame.tiling, self.shape, frame.filter)
        k = rows.shape[1]
        if self.renderer is not None and gbuffer.get("orthographic") and light.position is None:
            # One view and one light for every pixel: the generator's own reflectance field at that pair.
            field = HeightfieldRenderer(self.renderer.surface, l[:1], self.renderer.settings).render_view(v[0])[0]
            values = field[rows.ravel(), cols.ravel()]
        else:
            values = self.texel_values(rows.ravel(), cols.ravel(), np.repeat(v, k, axis=0), np.repeat(l, k, axis=0))
        out[mask] = np.einsum("pk,pkc->pc", weights.astype(np.float64), values.reshape(len(v), k, 3))
        return out


class PathTracedTruth:
    """The path tracer's truth frames of a clean path-traced BTF (see the module docstring).

    ``btf``: a :class:`btfbench.data.container.BTF` with :func:`truth_kind` ``"pathtraced"``.  The tile is
    rebuilt from the recorded material and texel count and must have the recorded geometry hash; the path
    settings (spp, depths, exposure, jitter) and the seed are the recorded ones.  Raises ``ValueError`` naming
    the data when the provenance does not regenerate it, and
    :class:`~btfbench.data.synthetic.mitsuba_backend.MitsubaUnavailable` (a ``ValueError``) without Mitsuba.
    ``info``: what rendered the truth (Mitsuba variant and versions, spp, seed, renderer hash, and whether that
    hash is the one the data recorded).
    """

    def __init__(self, btf):
        meta = btf.meta or {}
        if truth_kind(btf) != "pathtraced":
            raise ValueError(f"{btf.name}: not a clean path-traced rendering with its pathtrace provenance")
        pt = meta["pathtrace"]
        self.material, self.texels, self.seed = meta["material"], int(meta["texels"]), int(pt.get("seed", 0))
        self.shape = (btf.height, btf.width)
        known = {f.name for f in fields(PathSettings)}
        self.settings = PathSettings(**{k: v for k, v in (pt.get("settings") or {}).items() if k in known})
        from_meta = (pt.get("scene") or {}).get("geometry_hash")
        self.geometry = yarn_geometry(YARN_OF[self.material], self.texels)
        if from_meta is not None and geometry_hash(self.geometry) != from_meta:
            raise ValueError(f"{btf.name}: its recorded yarn geometry ({from_meta}) is not that of {self.material} at "
                             f"{self.texels}^2 (provenance does not regenerate it)")
        self.intersector = MeshIntersector(*self.geometry.replicated())
        self.info = {**variant_record(), "spp": int(self.settings.spp), "seed": self.seed,
                     "renderer": renderer_hash(), "renderer_recorded": pt.get("renderer"),
                     "stream": f"{TRUTH_STREAM} + frame index"}

    def texel_field(self, view, light, stream: int) -> np.ndarray:
        """The tile's BTF values ``[N, N, 3]`` float32 (rows y, columns x) at unit tangent ``view`` and ``light``
        ``[3]``, the paths drawn from stream ``stream`` (a stored view ``i`` used stream ``i``)."""
        tracer = PathTracer(self.geometry, np.asarray(light, np.float64)[None], self.settings, self.intersector,
                            seed=self.seed)
        return tracer.render_view(np.asarray(view, np.float64), int(stream))[0]

    def render(self, frame, gbuffer: dict) -> np.ndarray:
        """The truth ``[S, S, 3]`` float32 linear of plane ``frame`` on ``gbuffer`` (0 outside its mask)."""
        if not gbuffer.get("orthographic") or frame.scene not in PATHTRACED_SCENES:
            raise ValueError(f"path-traced truth is rendered on the orthographic plane only, not on {frame.scene!r}")
        mask = gbuffer["mask"]
        out = np.zeros(mask.shape + (3,), np.float32)
        if not mask.any():
            return out
        v, l, uv = pixel_directions(gbuffer, frame.camera, frame.lights[0])     # one view, one light: the plane
        field = np.asarray(self.texel_field(v[0], l[0], truth_stream(frame)), np.float64)
        rows, cols, weights = texel_stencil(uv, frame.tiling, self.shape, frame.filter)
        out[mask] = np.einsum("pk,pkc->pc", weights.astype(np.float64), field[rows, cols])
        return out


def measured_truth(btf, frame, gbuffer: dict) -> np.ndarray:
    """The measured image of ``frame``'s (view, light) sample ``[S, S, 3]`` float32 on the plane ``gbuffer``,
    through the frame's texel filter."""
    mask = gbuffer["mask"]
    out = np.zeros(mask.shape + (3,), np.float32)
    image = np.asarray(btf.data[frame.view_index, frame.light_index], np.float64)     # [H, W, 3]
    rows, cols, weights = texel_stencil(np.asarray(gbuffer["uv"])[mask], frame.tiling, (btf.height, btf.width),
                                        frame.filter)
    out[mask] = np.einsum("pk,pkc->pc", weights.astype(np.float64), image[rows, cols])
    return out
