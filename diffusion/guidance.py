"""Test-time guidance of the sampler (TetraDiffusion's supplement, "Test time guidance").

At each reverse step t the sampler's mean prediction x_hat(z_t; t) is turned into a mesh by
the differentiable marching tets (tetrapipe.pipeline.marching: a vertex per sign-crossing
edge, colours interpolated with the position weights), guiding losses are evaluated on that
mesh, and x_hat is moved along their gradient before the step's posterior mean is formed
(`Diffusion.sample(guide=...)`). The gradient flows through the losses, the renderer (for
`image`), marching tets, the channel de-normalisation, the un-pruning and the
de-standardisation back to x_hat; the network is not differentiated (its Jacobian would
cost a U-Net backward per step).

Terms (`parse_term("TERM=VALUE[@WEIGHT]")`), each a dimensionless loss L_k >= 0:
- `volume=V`: enclosed volume of the mesh by the divergence theorem,
  sum over triangles of v0 . (v1 x v2) / 6 (faces wound outwards, so inside = positive), in
  the records' [-1, 1]^3 frame; L = ((vol - V) / V)^2.
- `extent=X,Y,Z`: the axis-aligned bounding box's side lengths (the paper's variant);
  L = mean_axis ((e - E) / E)^2.
- `color=#rrggbb`: area-weighted mean surface colour (face colour = mean of its three
  vertex colours, weights = triangle areas), sRGB in [0, 1] (the records' colour space);
  L = mean_channel (c - C)^2.
- `image=FILE[,CAMERA]`: a target picture (RGB on white, or RGBA: colour + alpha mask) or a
  silhouette (a grey-level image: white object on black), matched by rendering the mesh
  with an injected `RenderFn` (flows/ wires the project's renderer, tetrapipe.fitting) from
  CAMERA (`preview`, the preview sheet's view, by default; `front|back|left|right|top|bottom`
  or `AZ:EL[:DIST]` in degrees). L = mean_pixel (mask - M)^2 + (for colour targets)
  mean_pixel ||colour on white - target on white||^2 / 3.

The step: the raw gradients' scale depends on the resolution and on the term (a volume
gradient per vertex shrinks as h^2), so a fixed step size would need retuning per grid and
per term. Each term instead takes its Polyak step (the step along the gradient that reaches
L_k = 0 in the linearisation, for losses whose minimum is 0), on the normalised channels y
([-1, 1], data units, before standardisation):

    y <- clip(y - W s(t) sum_k w_k L_k g_k / ||g_k||^2, -1, 1),   g_k = dL_k / dy

with each entry of the move capped at MAX_MOVE; W the global weight (`--guide-weight`), w_k
the term's (`@WEIGHT`), s(t) the `Schedule`. For a squared residual L = r^2 the step with
W s w = 1 halves r (to first order), so weights near 1 are a full-strength guide whatever
the resolution, and the step falls to 0 as a term reaches its target. W = 0 (or every
w_k = 0) installs no guide at all: the samples are bit-identical to unguided ones of the same
seeds.

Which mesh (`GuideContext.surface`): "sign" (default) is the mesh `extract_mesh` will write
for these channels (the records' sign marching: each vertex at the midpoint of its deformed
edge), so the loss is measured on what the sample becomes; its sdf gradient is the
straight-through one (the sdf enters as sign(s) + s - stop_grad(s): the forward pass sees
+-1, the backward pass the derivative of sdf-interpolated marching at +-1, a bounded
sensitivity instead of the 1 / (s_b - s_a) of near-zero pairs); deform and colour gradients
are exact. "sdf" interpolates with the sdf values themselves (the fully differentiable
marching; exact gradients in every channel, but the mesh is not the one written when the
sdf values are far from +-1).

A step whose x_hat has no surface (no sign-crossing edge), or whose gradient is not finite,
is skipped (x_hat unchanged) and counted; nothing raises.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from tetrapipe.pipeline.marching import MarchingTets

TERMS = ("volume", "extent", "color", "image")
RAMPS = ("constant", "linear")
#: named cameras for `image=FILE,NAME`: view directions (the eye is at DIST along them)
NAMED_VIEWS = {"front": (0.0, 0.0, 1.0), "back": (0.0, 0.0, -1.0), "right": (1.0, 0.0, 0.0),
               "left": (-1.0, 0.0, 0.0), "top": (0.0, 1.0, 0.0), "bottom": (0.0, -1.0, 0.0)}
#: default camera distance of a named or AZ:EL camera (the preview sheet's radius)
VIEW_DISTANCE = 3.2
#: largest change of one normalised channel entry per step (the channels span [-1, 1])
MAX_MOVE = 0.5
#: image size the target is resized to (and rendered at) unless told
IMAGE_SIZE = 64

#: renders a mesh from a camera: (verts (V, 3), faces (F, 3) int64, colours (V, 3)) ->
#: (colour (H, W, 3), mask (H, W)) float tensors, differentiable in verts and colours
RenderFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
#: makes a RenderFn for a camera spec (`CameraSpec`) at a square image size
RendererFactory = Callable[["CameraSpec", int], RenderFn]


# ---------------------------------------------------------------------------- measures
def surface_measures(verts: torch.Tensor, faces: torch.Tensor,
                     colors: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Differentiable measures of a triangle mesh: {"volume" (), "extent" (3,), "area" (),
    "color" (3,) when colours are given}. verts (V, 3), faces (F, 3) int64 (F >= 1, wound
    outwards), colors (V, 3). Volume by the divergence theorem (sum of signed tetrahedra
    (0, v0, v1, v2)); extent = max - min of the vertices used by faces; colour = the
    area-weighted mean of the face colours (mean of their vertices')."""
    p = verts[faces]                                               # (F, 3, 3)
    cross = torch.linalg.cross(p[:, 1], p[:, 2], dim=1)
    volume = (p[:, 0] * cross).sum() / 6.0
    area_f = 0.5 * torch.linalg.norm(torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0],
                                                        dim=1), dim=1)
    used = p.reshape(-1, 3)
    out = {"volume": volume, "extent": used.max(0).values - used.min(0).values,
           "area": area_f.sum()}
    if colors is not None:
        cf = colors[faces].mean(1)                                 # (F, 3)
        out["color"] = (area_f[:, None] * cf).sum(0) / area_f.sum().clamp_min(1e-30)
    return out


def mesh_measures(verts, faces, colors) -> dict:
    """Plain-number `surface_measures` of a numpy mesh (e.g. a written sample); an empty
    mesh gives volume 0, extent and colour None."""
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        return {"volume": 0.0, "extent": None, "area": 0.0, "color": None}
    m = surface_measures(torch.as_tensor(np.asarray(verts, np.float64)), torch.from_numpy(f),
                         torch.as_tensor(np.asarray(colors, np.float64)))
    return {k: (v.tolist() if v.ndim else float(v)) for k, v in m.items()}


# ---------------------------------------------------------------------------- terms
@dataclass(frozen=True)
class CameraSpec:
    """`preview` (direction None: the caller's preview view) or an eye position: a unit
    `direction` at `distance` from the origin, looking at it."""

    name: str
    direction: tuple[float, float, float] | None = None
    distance: float = VIEW_DISTANCE

    @property
    def eye(self) -> np.ndarray | None:
        if self.direction is None:
            return None
        return np.asarray(self.direction, np.float64) * self.distance


def parse_camera(text: str) -> CameraSpec:
    """`preview` | `front|back|left|right|top|bottom` | `AZ:EL[:DIST]` (degrees; azimuth about
    +y from +z towards +x, elevation towards +y) -> CameraSpec; ValueError otherwise."""
    s = text.strip().lower()
    if s in ("", "preview"):
        return CameraSpec("preview")
    if s in NAMED_VIEWS:
        return CameraSpec(s, NAMED_VIEWS[s])
    parts = s.split(":")
    if len(parts) in (2, 3):
        try:
            nums = [float(x) for x in parts]
        except ValueError:
            nums = None
        if nums is not None and all(math.isfinite(x) for x in nums):
            az, el = math.radians(nums[0]), math.radians(nums[1])
            dist = nums[2] if len(nums) == 3 else VIEW_DISTANCE
            if not dist > 0:
                raise ValueError(f"camera distance must be > 0, got {text!r}")
            d = (math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az))
            return CameraSpec(s, d, dist)
    raise ValueError(f"bad camera {text!r}: use preview, {', '.join(NAMED_VIEWS)} or AZ:EL[:DIST] "
                     f"(degrees)")


@dataclass(frozen=True)
class ImageTarget:
    """A target picture resized to `size`: colour (H, W, 3) in [0, 1] or None (a
    silhouette), mask (H, W) in [0, 1]."""

    path: str
    color: np.ndarray | None
    mask: np.ndarray

    @classmethod
    def load(cls, path: str | Path, size: int = IMAGE_SIZE) -> "ImageTarget":
        """RGBA: colour + alpha; RGB: colour on a white background (mask: not near-white);
        grey (L, 1, I, F): a silhouette, white object on black. ValueError when unreadable."""
        from PIL import Image, UnidentifiedImageError

        p = Path(path)
        if not p.is_file():
            raise ValueError(f"image {str(path)!r} not found")
        try:
            with Image.open(p) as im:
                im.load()
                mode = im.mode
                if mode in ("L", "1", "I", "F", "I;16"):
                    g = np.asarray(im.convert("F").resize((size, size), Image.BILINEAR), np.float64)
                    top = g.max() if g.max() > 1.0 else 1.0
                    return cls(str(p), None, np.clip(g / top, 0.0, 1.0))
                if "A" in im.getbands() or mode == "P" and "transparency" in im.info:
                    a = np.asarray(im.convert("RGBA").resize((size, size), Image.BILINEAR),
                                   np.float64) / 255.0
                    return cls(str(p), a[..., :3], a[..., 3])
                rgb = np.asarray(im.convert("RGB").resize((size, size), Image.BILINEAR),
                                 np.float64) / 255.0
        except (UnidentifiedImageError, OSError) as exc:
            raise ValueError(f"image {str(path)!r} is not a readable picture: {exc}") from None
        mask = (rgb.min(axis=2) < 0.98).astype(np.float64)   # anything not white is the object
        return cls(str(p), rgb, mask)


@dataclass(frozen=True)
class Term:
    """One guiding term: kind (TERMS), target values, weight, its text; image terms carry
    the loaded `ImageTarget` and `CameraSpec`."""

    kind: str
    target: tuple[float, ...]
    weight: float = 1.0
    text: str = ""
    image: ImageTarget | None = field(default=None, compare=False)
    camera: CameraSpec | None = None

    @property
    def name(self) -> str:
        return self.kind


_HEX = re.compile(r"^#?([0-9a-fA-F]{6})$")


def _number(s: str, what: str) -> float:
    try:
        x = float(s)
    except ValueError:
        raise ValueError(f"{what}: {s!r} is not a number") from None
    if not math.isfinite(x):
        raise ValueError(f"{what}: {s!r} is not finite")
    return x


def parse_term(text: str, image_size: int = IMAGE_SIZE) -> Term:
    """`TERM=VALUE[@WEIGHT]` -> Term; ValueError with the reason for anything else.

    volume=V (V > 0), extent=X,Y,Z (each > 0), color=#rrggbb, image=FILE[,CAMERA] (the file
    is read here); WEIGHT a finite number >= 0 (default 1)."""
    raw = str(text).strip()
    if "=" not in raw:
        raise ValueError(f"guide term {text!r}: expected TERM=VALUE[@WEIGHT] with TERM one of "
                         f"{', '.join(TERMS)}")
    kind, value = (s.strip() for s in raw.split("=", 1))
    kind = kind.lower()
    if kind not in TERMS:
        raise ValueError(f"guide term {text!r}: unknown term {kind!r} (one of {', '.join(TERMS)})")
    weight = 1.0
    if "@" in value:
        value, w = value.rsplit("@", 1)
        weight = _number(w.strip(), f"guide term {text!r}: weight")
        if weight < 0:
            raise ValueError(f"guide term {text!r}: weight must be >= 0, got {weight:g}")
        value = value.strip()
    if not value:
        raise ValueError(f"guide term {text!r}: no value")
    if kind == "volume":
        v = _number(value, f"guide term {text!r}: volume")
        if not v > 0:
            raise ValueError(f"guide term {text!r}: volume must be > 0, got {v:g}")
        return Term(kind, (v,), weight, raw)
    if kind == "extent":
        parts = [p.strip() for p in value.split(",")]
        if len(parts) != 3:
            raise ValueError(f"guide term {text!r}: extent needs X,Y,Z, got {len(parts)} values")
        e = tuple(_number(p, f"guide term {text!r}: extent") for p in parts)
        if not all(x > 0 for x in e):
            raise ValueError(f"guide term {text!r}: extent values must be > 0")
        return Term(kind, e, weight, raw)
    if kind == "color":
        m = _HEX.match(value)
        if not m:
            raise ValueError(f"guide term {text!r}: colour must be #rrggbb, got {value!r}")
        h = m.group(1)
        return Term(kind, tuple(int(h[i:i + 2], 16) / 255.0 for i in (0, 2, 4)), weight, raw)
    path, _, cam = value.partition(",")
    camera = parse_camera(cam)
    target = ImageTarget.load(path.strip(), image_size)
    return Term(kind, (), weight, raw, image=target, camera=camera)


@dataclass(frozen=True)
class Schedule:
    """Guidance strength s(t) over the sampler's time t (1 = noise, 0 = data): 0 outside
    [t_min, t_max]; inside, `constant` 1 or `linear` rising from 0 at t_max to 1 at t_min."""

    t_max: float = 1.0
    t_min: float = 0.0
    ramp: str = "constant"

    def __post_init__(self):
        if not (0.0 <= self.t_min <= self.t_max <= 1.0):
            raise ValueError(f"guide schedule needs 0 <= t_min <= t_max <= 1, got "
                             f"t_min {self.t_min:g}, t_max {self.t_max:g}")
        if self.ramp not in RAMPS:
            raise ValueError(f"guide ramp must be one of {RAMPS}, got {self.ramp!r}")

    def __call__(self, t: float) -> float:
        if t > self.t_max + 1e-12 or t < self.t_min - 1e-12:
            return 0.0
        if self.ramp == "constant" or self.t_max == self.t_min:
            return 1.0
        return (self.t_max - t) / (self.t_max - self.t_min)

    def to_dict(self) -> dict:
        return {"t_max": self.t_max, "t_min": self.t_min, "ramp": self.ramp}


@dataclass(frozen=True)
class Guidance:
    """What to guide towards: terms, the global weight W, the schedule; `renderer` makes
    the image terms' RenderFn (needed iff an image term is present)."""

    terms: tuple[Term, ...]
    weight: float = 1.0
    schedule: Schedule = Schedule()
    renderer: RendererFactory | None = field(default=None, compare=False)
    image_size: int = IMAGE_SIZE

    def __post_init__(self):
        object.__setattr__(self, "terms", tuple(self.terms))
        if not (math.isfinite(self.weight) and self.weight >= 0):
            raise ValueError(f"guide weight must be a finite number >= 0, got {self.weight}")
        if any(t.kind == "image" for t in self.terms) and self.renderer is None:
            raise ValueError("an image guide term needs a renderer (tetrapipe sample wires the "
                             "project's; from Python pass Guidance(renderer=...))")

    @classmethod
    def parse(cls, texts: Sequence[str], weight: float = 1.0, schedule: Schedule = Schedule(),
              renderer: RendererFactory | None = None, image_size: int = IMAGE_SIZE) -> "Guidance":
        return cls(tuple(parse_term(t, image_size) for t in texts), float(weight), schedule,
                   renderer, image_size)

    @property
    def active(self) -> bool:
        """False when nothing would move: no terms, W = 0 or every term weight 0."""
        return self.weight > 0 and any(t.weight > 0 for t in self.terms)

    def to_dict(self) -> dict:
        return {"terms": [{"kind": t.kind, "target": list(t.target) if t.kind != "image"
                           else {"file": t.image.path, "camera": t.camera.name},
                           "weight": t.weight, "text": t.text} for t in self.terms],
                "weight": self.weight, "schedule": self.schedule.to_dict()}


# ---------------------------------------------------------------------------- the channel -> mesh map
@dataclass
class GuideContext:
    """How a sample's process-space x_hat (1, K, 7) becomes a mesh: the diffusion (its
    un-standardisation), the pruning (or None), the grid and the dataset's deform bound."""

    diffusion: object
    grid: object
    deform_bound: float
    pruning: object | None = None
    clip: bool = True
    device: object = "cpu"
    surface_mode: str = "sign"

    def __post_init__(self):
        if self.surface_mode not in ("sign", "sdf"):
            raise ValueError(f"surface_mode must be 'sign' or 'sdf', got {self.surface_mode!r}")
        self.marching = MarchingTets.from_grid(self.grid, device=self.device)
        self._verts = torch.from_numpy(np.asarray(self.grid.vertices)).to(self.device)
        self.spacing = float(self.grid.spacing)

    def raw_channels(self, y: torch.Tensor) -> torch.Tensor:
        """Normalised channels y (K, 7) in [-1, 1] -> raw (N, 7) on the full grid (sdf,
        deform in units of h, colour in [0, 1]), differentiably."""
        if self.pruning is not None:
            y = self.pruning.unprune(y)
        return torch.cat([y[:, :1], y[:, 1:4] * self.deform_bound, (y[:, 4:7] + 1.0) * 0.5], 1)

    def surface(self, raw: torch.Tensor):
        """raw (N, 7) -> marching tets Surface on the deformed grid (differentiable in sdf,
        deform and colour; `surface_mode` says how the sdf enters, module docstring)."""
        pos = self._verts.to(raw) + raw[:, 1:4] * self.spacing
        sdf = raw[:, 0]
        if self.surface_mode == "sign":
            sign = torch.where(sdf.detach() < 0, -1.0, 1.0).to(sdf)
            sdf = sign + (sdf - sdf.detach())
        return self.marching.extract(pos, sdf.contiguous(), raw[:, 4:7].clamp(0.0, 1.0))


def term_loss(term: Term, verts: torch.Tensor, faces: torch.Tensor, colors: torch.Tensor,
              render: RenderFn | None = None) -> tuple[torch.Tensor, object]:
    """(L_k, its measured value as plain numbers) of one term on one mesh (F >= 1)."""
    if term.kind == "image":
        rgb, mask = render(verts, faces, colors)
        tm = torch.as_tensor(term.image.mask, dtype=mask.dtype, device=mask.device)
        loss = (mask - tm).square().mean()
        if term.image.color is not None:
            tc = torch.as_tensor(term.image.color, dtype=rgb.dtype, device=rgb.device)
            on_white = rgb * mask[..., None] + (1.0 - mask[..., None])
            target = tc * tm[..., None] + (1.0 - tm[..., None])
            loss = loss + (on_white - target).square().mean()
        return loss, {"mask_iou": float(((mask.detach() > 0.5) & (tm > 0.5)).sum()
                                        / max(int(((mask.detach() > 0.5) | (tm > 0.5)).sum()), 1))}
    m = surface_measures(verts, faces, colors if term.kind == "color" else None)
    tgt = torch.tensor(term.target, dtype=verts.dtype, device=verts.device)
    if term.kind == "volume":
        return ((m["volume"] - tgt[0]) / tgt[0]).square(), float(m["volume"].detach())
    if term.kind == "extent":
        return ((m["extent"] - tgt) / tgt).square().mean(), m["extent"].detach().tolist()
    return (m["color"] - tgt).square().mean(), m["color"].detach().tolist()


def guidance_loss(guidance: Guidance, ctx: GuideContext, y: torch.Tensor,
                  renders: dict | None = None):
    """Per-term losses of normalised channels y (K, 7): [(term, L_k, value)], or None when
    the mesh has no faces. renders: {term index: RenderFn} for image terms."""
    s = ctx.surface(ctx.raw_channels(y))
    if s.faces.shape[0] == 0:
        return None
    out = []
    for k, term in enumerate(guidance.terms):
        if term.weight == 0:
            continue
        loss, value = term_loss(term, s.verts, s.faces, s.feats,
                                (renders or {}).get(k))
        out.append((term, loss, value))
    return out


class GuideRun:
    """The guide of one sample: `Diffusion.sample(guide=self)`; keeps its trace.

    `__call__(i, t, z, x_hat)` returns the moved x_hat (or x_hat itself on a step the
    schedule gives 0, or one that is skipped). trace: one dict per step the schedule
    reaches: {"step", "t", "weight" (W s(t)), "loss" (sum_k w_k L_k), "terms": {kind:
    {"loss", "value", "weight"}}, "move" (max |change| of y)} or {"step", "t", "weight",
    "skipped": "no surface" | "non-finite gradient"}."""

    def __init__(self, guidance: Guidance, ctx: GuideContext, log: Callable[[dict], None] | None = None):
        self.guidance, self.ctx = guidance, ctx
        self.trace: list[dict] = []
        self.skipped = 0
        self.applied = 0
        self.log = log
        self.renders = {}
        for k, term in enumerate(guidance.terms):
            if term.kind == "image":
                self.renders[k] = guidance.renderer(term.camera, guidance.image_size)

    def __call__(self, i: int, t: float, z: torch.Tensor, x_hat: torch.Tensor) -> torch.Tensor:
        s = self.guidance.schedule(t)
        w = self.guidance.weight * s
        if w == 0:
            return x_hat
        rec = {"step": int(i), "t": float(t), "weight": float(w)}
        dif = self.ctx.diffusion
        with torch.enable_grad():
            y = dif.unstandardize(x_hat.detach()[0]).clone().requires_grad_(True)
            terms = guidance_loss(self.guidance, self.ctx, y, self.renders)
            if terms is None:
                return self._skip(rec, "no surface", x_hat)
            move = torch.zeros_like(y)
            total = 0.0
            rec["terms"] = {}
            for term, loss, value in terms:
                (g,) = torch.autograd.grad(loss, y, retain_graph=True, allow_unused=True)
                lval = float(loss.detach())
                rec["terms"][term.kind] = {"loss": lval, "value": value, "weight": term.weight}
                total += term.weight * lval
                if g is None or lval == 0.0:
                    continue
                if not bool(torch.isfinite(g).all()) or not math.isfinite(lval):
                    return self._skip(rec, "non-finite gradient", x_hat)
                gg = float(g.double().square().sum())
                if gg == 0.0:
                    continue
                move = move + (term.weight * lval / gg) * g
        rec["loss"] = total
        y_new = y.detach() - (w * move).clamp(-MAX_MOVE, MAX_MOVE)
        if self.ctx.clip:
            y_new = y_new.clamp(-1.0, 1.0)
        rec["move"] = float((y_new - y.detach()).abs().max())
        self.applied += 1
        self._record(rec)
        return dif.standardize(y_new)[None].to(x_hat.dtype)

    def _skip(self, rec: dict, why: str, x_hat: torch.Tensor) -> torch.Tensor:
        rec["skipped"] = why
        self.skipped += 1
        self._record(rec)
        return x_hat

    def _record(self, rec: dict) -> None:
        self.trace.append(rec)
        if self.log is not None:
            self.log(rec)

    def summary(self) -> dict:
        """{"applied", "skipped", "first_loss", "last_loss", "trace"}."""
        losses = [r["loss"] for r in self.trace if "loss" in r]
        return {"applied": self.applied, "skipped": self.skipped,
                "first_loss": losses[0] if losses else None,
                "last_loss": losses[-1] if losses else None, "trace": self.trace}
