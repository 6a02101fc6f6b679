"""The synthetic lumen's renderer: :class:`LumenScene` (one scene, any frame on demand), whole
sequences (:func:`render_sequence`) and the on-demand training triplets (:class:`SyntheticLumenDataset`).

Part of :mod:`selfsup_depth.data.synthetic`, whose docstring says what is modelled and the conventions.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from selfsup_depth._checks import check_floating, check_shape
from selfsup_depth.data.synthetic.camera import build_camera_path
from selfsup_depth.data.synthetic.config import LumenConfig, check_config, check_int, check_size
from selfsup_depth.data.synthetic.scene import LumenGeometry, LumenTables, sdf_with_gradient
from selfsup_depth.data.synthetic.texture import build_texture
from selfsup_depth.geometry import invert_transform, normalized_to_pixel_intrinsics, pixel_grid

__all__ = [
    "LumenScene",
    "SyntheticLumenDataset",
    "SyntheticSequence",
    "camera_rays",
    "derive_seed",
    "relative_pose",
    "render_sequence",
]

logger = logging.getLogger(__name__)

_GAMMA = 1.6
_TILES = (8, 4)  # pixels per side of the cones traced before the rays, coarse to fine


def derive_seed(seed: int, *keys: int) -> int:
    """A well-mixed 63-bit seed from `seed` and integer keys (a sequence, a frame).

    Examples:
        >>> derive_seed(0, 1) == derive_seed(0, 1) != derive_seed(0, 2)
        True
    """
    return int(np.random.SeedSequence([int(seed), *map(int, keys)]).generate_state(1, np.uint64)[0] >> 1)


class LumenScene:
    """One procedural lumen and the camera's trajectory through it; renders any frame on demand.

    Rendering frame `t` depends only on `(seed, config, t)`, not on which frames were rendered
    before, so frames can be rendered in any order, in parallel or again.

    Args:
        num_frames: number of frames of the trajectory (>= 2).
        seed: non-negative int; the whole scene is a function of it.
        config: :class:`LumenConfig`; `None` for the defaults.

    Attributes:
        T_cam_from_world: camera poses `(num_frames, 4, 4)`, float64, mm.
        camera_clearance: `f` at each camera centre `(num_frames,)`, mm: positive inside the lumen
            (about the distance to the wall).

    Examples:
        >>> scene = LumenScene(3, seed=1)
        >>> image, depth = scene.render(1, 16, 20)
        >>> image.shape, depth.shape, bool(depth.min() > 0)
        (torch.Size([3, 16, 20]), torch.Size([1, 16, 20]), True)
    """

    def __init__(self, num_frames: int, seed: int = 0, config: LumenConfig | None = None) -> None:
        self.num_frames = check_int(num_frames, "num_frames", 2)
        self.seed = check_int(seed, "seed", 0)
        self.config = check_config(config)
        gen = torch.Generator().manual_seed(self.seed)
        cfg = self.config
        speed = float(torch.empty(1, dtype=torch.float64).uniform_(*cfg.speed_mm, generator=gen))
        t = torch.arange(self.num_frames, dtype=torch.float64)
        phase = float(torch.rand(1, generator=gen, dtype=torch.float64)) * 2 * math.pi
        steps = speed * (1.0 + 0.3 * torch.sin(2 * math.pi * t / 37.0 + phase))
        z_cam = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(steps[1:], 0)])
        self.geometry = LumenGeometry(cfg, z_cam, gen)
        self.T_cam_from_world = build_camera_path(cfg, self.geometry, z_cam, gen)
        self.camera_clearance = self.geometry.clearance(invert_transform(self.T_cam_from_world)[:, :3, 3])
        if float(self.camera_clearance.min()) < 1.0:
            logger.warning(
                "seed %d: the camera passes %.2f mm from the wall", self.seed, float(self.camera_clearance.min())
            )
        self.texture = build_texture(cfg, self.geometry, gen)
        log_gain = torch.zeros(self.num_frames, dtype=torch.float64)
        innovations = torch.randn(self.num_frames, generator=gen, dtype=torch.float64) * cfg.brightness_jitter
        for i in range(1, self.num_frames):
            log_gain[i] = 0.85 * log_gain[i - 1] + innovations[i]
        self.gain = torch.exp(log_gain)
        self._tables: dict[tuple[int, str], LumenTables] = {}

    def __repr__(self) -> str:
        return f"LumenScene(num_frames={self.num_frames}, seed={self.seed})"

    def intrinsics(self, height: int, width: int) -> torch.Tensor:
        """Pixel intrinsics `(3, 3)` float32 of an `height x width` rendering.

        Examples:
            >>> LumenScene(2).intrinsics(256, 320)[0]
            tensor([262.4000,   0.0000, 160.0000])
        """
        height, width = check_size((height, width), "height, width")
        K_norm = torch.tensor(self.config.K_normalized, dtype=torch.float32)
        return normalized_to_pixel_intrinsics(K_norm, height, width)

    def tables(self, frame: int, device: torch.device | str = "cpu") -> LumenTables:
        """The interpolation tables of frame `frame` on `device` (per frame only with peristalsis)."""
        key = (frame if self.config.peristalsis > 0 else 0, str(device))
        if key not in self._tables:
            cpu = self._tables.get((key[0], "cpu")) or self.geometry.tables(key[0])
            self._tables = {(key[0], "cpu"): cpu, key: cpu.to(device)}
        return self._tables[key]

    def stereo_poses(self, baseline_mm: float) -> torch.Tensor:
        """`T_cam_from_world` `(num_frames, 4, 4)` float64 of the right camera of a rectified stereo pair.

        The right camera has the left (the trajectory's) camera's orientation and sits `baseline_mm`
        along its +x axis: ``X_right = X_left + (-baseline_mm, 0, 0)``, SCARED's ``T`` convention.

        Raises:
            ValueError: `baseline_mm` is not a positive finite number.
        """
        if isinstance(baseline_mm, bool) or not isinstance(baseline_mm, (int, float)) or not 0 < baseline_mm < math.inf:
            raise ValueError(f"baseline_mm: expected a positive number of mm, got {baseline_mm!r}")
        right_from_left = torch.eye(4, dtype=torch.float64)
        right_from_left[0, 3] = -float(baseline_mm)
        return right_from_left @ self.T_cam_from_world

    def render(
        self,
        frame: int,
        height: int,
        width: int,
        device: torch.device | str = "cpu",
        *,
        baseline_mm: float | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Render one frame (the left camera's, or with `baseline_mm` the right camera's).

        Args:
            frame: frame index in `[0, num_frames)`.
            height: image height in pixels (>= 8).
            width: image width in pixels (>= 8).
            device: where to compute.
            baseline_mm: render the right camera of a rectified pair this far along +x
                (:meth:`stereo_poses`), with the same K, light at its own centre and its own noise.

        Returns:
            `(image, depth)`: image `(3, H, W)` float32 in [0, 1] and z-depth `(1, H, W)` float32, mm.

        Examples:
            >>> image, depth = LumenScene(2, seed=3).render(0, 8, 10)
            >>> bool((image >= 0).all() and (image <= 1).all()), bool(torch.isfinite(depth).all())
            (True, True)
        """
        frame = check_int(frame, "frame", 0)
        if frame >= self.num_frames:
            raise ValueError(f"frame: expected an index < num_frames = {self.num_frames}, got {frame}")
        height, width = check_size((height, width), "height, width")
        device = torch.device(device)
        T_cam_from_world = self.T_cam_from_world if baseline_mm is None else self.stereo_poses(baseline_mm)
        with torch.no_grad():  # not inference_mode: the outputs may feed a network being trained
            return _render(self, frame, height, width, device, T_cam_from_world[frame], right=baseline_mm is not None)


@lru_cache(maxsize=8)
def camera_rays(height: int, width: int, K: tuple[float, ...], device: torch.device):
    """The per-pixel ray tables of an `height x width` camera with pixel intrinsics `K` (9 numbers, row-major).

    Cached for the last few `(height, width, K, device)`: treat the results as read-only.

    Returns:
        `(unit, z_per_length, radius2, cone_levels, cone_of_ray)`: unit camera-frame rays `(3, n)`
        (`n = height * width`, row-major pixels), `1 / |K^-1 [u, v, 1]|` `(n,)` (the z-depth per unit
        ray length), the vignetting radius^2 `(n,)` (0 at the principal point, 1 at a corner), all
        float32; then, per tile size traced before the rays (coarse to fine), a tuple of cone axes
        `(m, 3)`, half-angles `(m,)` (radians) and the index of each cone's parent cone `(m,)`; and the
        finest cone of each ray `(n,)`.

    Examples:
        >>> K = (20.0, 0.0, 9.5, 0.0, 20.0, 7.5, 0.0, 0.0, 1.0)
        >>> unit, z_per_length, radius2, levels, cone_of_ray = camera_rays(16, 20, K, torch.device("cpu"))
        >>> unit.shape, len(levels), round(float(z_per_length.max()), 3)
        (torch.Size([3, 320]), 2, 0.999)
    """
    K_t = torch.tensor(K, dtype=torch.float64).reshape(3, 3)
    rays = torch.linalg.inv(K_t) @ pixel_grid(height, width, "cpu", torch.float64)
    inv_norm = torch.rsqrt((rays * rays).sum(dim=0))
    uv = pixel_grid(height, width, "cpu", torch.float64)[:2]
    centre = K_t[:2, 2:3]
    corner = torch.maximum(centre, torch.tensor([[width - 1.0], [height - 1.0]], dtype=torch.float64) - centre)
    radius2 = (((uv - centre) / corner) ** 2).sum(dim=0) / 2.0
    # Cones over tiles of TxT pixels for each T of _TILES (coarse to fine): the axis through the
    # tile's centre and the largest angle between it and the tile's rays (plus a margin). Each cone
    # lies inside its parent (the tile of the coarser level that holds it).
    v, u = uv[1].long(), uv[0].long()
    unit = rays * inv_norm
    levels: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    parent: torch.Tensor | None = None
    for tile in _TILES:
        tiles_w = -(-width // tile)
        cone_of_ray = (v // tile) * tiles_w + (u // tile)
        n_cones = (-(-height // tile)) * tiles_w
        axes = torch.zeros(3, n_cones, dtype=torch.float64).index_add_(1, cone_of_ray, unit)
        axes = axes / torch.sqrt((axes * axes).sum(dim=0))
        cos = (axes[:, cone_of_ray] * unit).sum(dim=0).clamp(-1.0, 1.0)
        angle = torch.zeros(n_cones, dtype=torch.float64).scatter_reduce_(0, cone_of_ray, torch.acos(cos), "amax")
        cone_parent = torch.zeros(n_cones, dtype=torch.long)
        if parent is not None:
            cone_parent.scatter_(0, cone_of_ray, parent)
        levels.append((axes.T.float().contiguous().to(device), (angle * 1.05 + 1e-6).float().to(device),
                       cone_parent.to(device)))  # fmt: skip
        parent = cone_of_ray
    assert parent is not None, "_TILES is never empty"
    tensors = (unit, inv_norm, radius2)
    return (*(x.to(device=device, dtype=torch.float32).contiguous() for x in tensors), levels, parent.to(device))


def _render(
    scene: LumenScene,
    frame: int,
    height: int,
    width: int,
    device: torch.device,
    T_cam_from_world: torch.Tensor,
    right: bool = False,
):
    cfg = scene.config
    K = scene.intrinsics(height, width)
    unit_rays, z_per_length, radius2, cone_levels, cone_of_ray = camera_rays(
        height, width, tuple(K.flatten().tolist()), device
    )
    T_world_from_cam = invert_transform(T_cam_from_world[None])[0]
    R = T_world_from_cam[:3, :3].to(device=device, dtype=torch.float32)
    origin = T_world_from_cam[:3, 3].to(device=device, dtype=torch.float32)
    directions = (R @ unit_rays).T.contiguous()  # (n, 3) unit, world frame
    cones = ([(axes @ R.T, angles, parent) for axes, angles, parent in cone_levels], cone_of_ray)
    tables = scene.tables(frame, device)
    geometry = scene.geometry
    polyps = geometry.polyps_near(float(origin[2]) - 5.0, float(origin[2]) + geometry.view_range, device)
    pixel_angle = 1.0 / float(max(K[0, 0], K[1, 1]))
    distance = geometry.trace(tables, origin, directions, polyps, pixel_angle, cones)
    points = torch.addcmul(origin, distance[:, None], directions)
    f, (gx, gy, gz), phi = sdf_with_gradient(geometry, tables, points, polyps)
    depth = (distance * z_per_length).reshape(1, height, width)
    albedo = scene.texture.sample(phi, points[:, 2])  # (3, n)
    if not cfg.shading:
        image = albedo
    else:
        # Light and eye at the camera centre: the Blinn-Phong half vector is the view direction.
        dx, dy, dz = (directions[:, k] for k in range(3))
        cos_i = (-(gx * dx + gy * dy + gz * dz) * torch.rsqrt(gx * gx + gy * gy + gz * gz)).clamp_(1e-6, 1.0)
        ratio = cfg.reference_distance_mm / distance.clamp_min(0.5)
        light = (
            ratio * ratio * (cfg.exposure * float(scene.gain[frame])) * (1.0 - cfg.vignetting * radius2).clamp_min_(0)
        )
        specular = torch.exp((torch.log(cos_i) * cfg.shininess).clamp_min_(-30.0)) * cfg.specular
        radiance = light * torch.addcmul(specular, albedo, cos_i + cfg.ambient)
        # Exposure curve 1 - exp(-x), then a display gamma.
        image = torch.exp(torch.log((1.0 - torch.exp(-radiance)).clamp_min_(1e-6)) * (1.0 / _GAMMA))
    if cfg.noise_std > 0:
        gen = torch.Generator().manual_seed(derive_seed(scene.seed, frame, *((1,) if right else ())))
        image = image + cfg.noise_std * torch.randn(image.shape, generator=gen).to(device)
    image = image.clamp(0.0, 1.0).reshape(3, height, width)
    logger.debug("frame %d: residual |f| max %.2e mm", frame, float(f.abs().max()))
    return image, depth


@dataclass
class SyntheticSequence:
    """A rendered sequence: images, exact depth, intrinsics and poses.

    Attributes:
        images: `(N, 3, H, W)` float32 in [0, 1].
        depth: z-depth `(N, 1, H, W)` float32, mm.
        K: pixel intrinsics `(3, 3)` float32.
        T_cam_from_world: camera poses `(N, 4, 4)` float64, mm.
        seed: the scene's seed.

    Examples:
        >>> seq = render_sequence(3, (16, 20), seed=0)
        >>> seq.T_src_from_tgt(2, 1).shape, len(seq)
        (torch.Size([4, 4]), 3)
    """

    images: torch.Tensor
    depth: torch.Tensor
    K: torch.Tensor
    T_cam_from_world: torch.Tensor
    seed: int = 0

    def __len__(self) -> int:
        return self.images.shape[0]

    def T_src_from_tgt(self, src: int, tgt: int) -> torch.Tensor:
        """`(4, 4)` float64 transform from frame `tgt`'s camera to frame `src`'s camera."""
        return relative_pose(self.T_cam_from_world, src, tgt)


def relative_pose(T_cam_from_world: torch.Tensor, src: int, tgt: int) -> torch.Tensor:
    """`T_src_from_tgt = T_cam_from_world[src] @ inv(T_cam_from_world[tgt])`, `(4, 4)`.

    Args:
        T_cam_from_world: `(N, 4, 4)` camera poses.
        src: source frame index.
        tgt: target frame index.

    Examples:
        >>> T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
        >>> T[1, 2, 3] = -2.0  # the camera moved 2 mm forward
        >>> relative_pose(T, 1, 0)[2, 3].item()
        -2.0
    """
    check_floating(T_cam_from_world, "T_cam_from_world")
    dims = check_shape(T_cam_from_world, "N 4 4", "T_cam_from_world")
    for name, index in (("src", src), ("tgt", tgt)):
        check_int(index, name, 0)
        if index >= dims["N"]:
            raise ValueError(f"{name}: expected a frame index < {dims['N']}, got {index}")
    return T_cam_from_world[src] @ invert_transform(T_cam_from_world[tgt : tgt + 1])[0]


def render_sequence(
    num_frames: int,
    size: tuple[int, int] = (256, 320),
    seed: int = 0,
    config: LumenConfig | None = None,
    device: torch.device | str = "cpu",
) -> SyntheticSequence:
    """Render a whole sequence of `num_frames` frames at `size = (height, width)`.

    Examples:
        >>> seq = render_sequence(2, (16, 20), seed=4)
        >>> seq.images.shape, seq.depth.shape, seq.K.shape, seq.T_cam_from_world.dtype
        (torch.Size([2, 3, 16, 20]), torch.Size([2, 1, 16, 20]), torch.Size([3, 3]), torch.float64)
    """
    height, width = check_size(size)
    scene = LumenScene(num_frames, seed, config)
    frames = [scene.render(i, height, width, device) for i in range(scene.num_frames)]
    return SyntheticSequence(
        images=torch.stack([f[0] for f in frames]),
        depth=torch.stack([f[1] for f in frames]),
        K=scene.intrinsics(height, width),
        T_cam_from_world=scene.T_cam_from_world.clone(),
        seed=scene.seed,
    )


class SyntheticLumenDataset(torch.utils.data.Dataset):
    """Frame triplets `(t-1, t, t+1)` of `num_sequences` synthetic sequences, rendered on demand.

    Sequence `s` uses the scene seed `derive_seed(seed, s)`. Frames are rendered when asked for;
    with `cache=True` each rendered frame is kept in memory (about `16 * H * W` bytes per frame).

    Args:
        num_sequences: number of sequences (>= 1).
        num_frames: frames per sequence (>= 3: a sample needs both neighbours).
        size: `(height, width)` of the images.
        seed: non-negative int.
        config: :class:`LumenConfig`; `None` for the defaults.
        cache: keep rendered frames in memory.

    Examples:
        >>> ds = SyntheticLumenDataset(1, 3, (16, 20))
        >>> sample = ds[0]
        >>> len(ds), sample["color"].shape, sample["T_next_from_tgt"].shape, sample["frame"]
        (1, torch.Size([3, 16, 20]), torch.Size([4, 4]), 1)
    """

    def __init__(
        self,
        num_sequences: int,
        num_frames: int,
        size: tuple[int, int] = (256, 320),
        seed: int = 0,
        config: LumenConfig | None = None,
        cache: bool = False,
    ) -> None:
        self.num_sequences = check_int(num_sequences, "num_sequences", 1)
        self.num_frames = check_int(num_frames, "num_frames", 3)
        self.size = check_size(size)
        self.seed = check_int(seed, "seed", 0)
        self.config = check_config(config)
        self.cache = bool(cache)
        self._scenes: dict[int, LumenScene] = {}
        self._frames: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = {}

    def __len__(self) -> int:
        return self.num_sequences * (self.num_frames - 2)

    def scene(self, sequence: int) -> LumenScene:
        """The :class:`LumenScene` of sequence `sequence` (built once)."""
        if sequence not in self._scenes:
            seed = derive_seed(self.seed, sequence)
            self._scenes[sequence] = LumenScene(self.num_frames, seed, self.config)
        return self._scenes[sequence]

    def _frame(self, sequence: int, frame: int) -> tuple[torch.Tensor, torch.Tensor]:
        key = (sequence, frame)
        if key in self._frames:
            return self._frames[key]
        rendered = self.scene(sequence).render(frame, *self.size)
        if self.cache:
            self._frames[key] = rendered
        return rendered

    def __getitem__(self, index: int) -> dict[str, torch.Tensor | int]:
        index = check_int(index, "index", -len(self))
        if index >= len(self):
            raise IndexError(f"index: expected < {len(self)}, got {index}")
        index %= len(self)
        sequence, frame = divmod(index, self.num_frames - 2)
        frame += 1
        scene = self.scene(sequence)
        color, depth = self._frame(sequence, frame)
        T = scene.T_cam_from_world
        return {
            "color": color,
            "color_prev": self._frame(sequence, frame - 1)[0],
            "color_next": self._frame(sequence, frame + 1)[0],
            "depth": depth,
            "K": scene.intrinsics(*self.size),
            "T_prev_from_tgt": relative_pose(T, frame - 1, frame).float(),
            "T_next_from_tgt": relative_pose(T, frame + 1, frame).float(),
            "sequence": sequence,
            "frame": frame,
        }
