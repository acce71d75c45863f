"""Settings of the synthetic subject studio, as typed dataclasses.

The defaults live in ``studio.toml`` beside this module (the full dataset) and
``quick.toml`` (overrides for ``--quick``); ``--config FILE`` overrides either. Every
amplitude is in millimetres, every angle in degrees, every fraction in [0, 1]. A
``(lo, hi)`` pair is a range a value is drawn from uniformly, per subject or per scan.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from dhmlite.errors import InputError
from dhmlite.io.files import read_toml

HERE = Path(__file__).resolve().parent


@dataclass
class TemplateConfig:
    """The procedural template hand (implicit surface -> marching cubes -> remesh)."""

    grid_mm: float = 0.9  #: marching-cubes spacing of the implicit surface
    target_verts: int = 12500  #: vertices after isotropic remeshing (DeepHandMesh: 12553)
    scale: float = 1.0  #: overall size (1 = a 187 mm long adult hand)
    max_influences: int = 4  #: skinning weights kept per vertex


@dataclass
class SubjectConfig:
    """How the hidden true subject differs from the template, and its pose effects."""

    bone_length: float = 0.08  #: each bone's length off by up to +-this fraction
    finger_thickness: float = 0.10  #: each digit's thickness off by up to +-this fraction
    palm_width: float = 0.10  #: palm width off by up to +-this fraction
    local_shape_mm: float = 1.2  #: amplitude of smooth local shape differences (normal offsets)
    local_shape_bumps: int = 40  #: Gaussian bumps making up the local shape field
    local_shape_radius_mm: float = 14.0  #: radius of those bumps
    knuckle_mm: float = 3.0  #: dorsal knuckle protrusion at 90 degrees of flexion
    knuckle_radius_mm: float = 7.0  #: extent of a knuckle along the bone
    fold_mm: float = 1.2  #: depth of the palmar crease at 90 degrees of flexion
    fold_radius_mm: float = 2.5  #: half-width of the crease
    bulge_mm: float = 1.5  #: palmar skin bulge either side of the crease at 90 degrees
    bulge_radius_mm: float = 7.0  #: extent of the bulge along the bone
    thenar_mm: float = 4.0  #: thenar bulge at full thumb opposition


@dataclass
class PoseConfig:
    """The grasp library (training poses) and the test sequences."""

    n_train: int = 1070  #: training poses
    n_test_sequences: int = 11  #: test sequences rest -> target -> rest
    n_val_sequences: int = 3  #: validation sequences, the same kind (split "val": what train validates on)
    sequence_frames: tuple[int, int] = (73, 84)  #: full-rate frames per test sequence (range)
    keep_every: int = 6  #: keep every k-th frame of a test sequence
    jitter_deg: float = 6.0  #: per-joint angle jitter around a grasp's prototype
    wrist_rotation_deg: float = 35.0  #: random global hand rotation (max angle)
    root_jitter_mm: float = 25.0  #: random wrist position (per axis, uniform +-)
    penetration_tol_mm: float = 1.5  #: allowed capsule interpenetration between digits
    min_test_distance_deg: float = 6.0  #: test targets differ from every training pose by this (RMS over joints)
    thumb_twist: float = 0.25  #: CMC axial rotation per degree of thumb opposition (anatomical coupling)


@dataclass
class ScanConfig:
    """Raw scans: truth + forearm, re-meshed by marching cubes, then spoiled."""

    enabled: bool = True  #: false: no scans (truth, keypoints and manifest only; fast)
    spacing_mm: float = 1.25  #: marching-cubes voxel size
    forearm_mm: tuple[float, float] = (80.0, 120.0)  #: forearm length beyond the wrist
    forearm_blend_mm: float = 6.0  #: smooth-union radius at the wrist
    noise_mm: tuple[float, float] = (0.2, 0.5)  #: Gaussian noise sigma along the normal
    holes: tuple[float, float] = (0.02, 0.08)  #: fraction of the surface area removed
    n_views: int = 8  #: virtual scanner views deciding what is unseen
    fragments: tuple[int, int] = (1, 5)  #: floating fragments per scan
    fragment_radius_mm: tuple[float, float] = (2.5, 6.0)
    spikes: tuple[int, int] = (4, 16)  #: spike vertices per scan
    spike_mm: tuple[float, float] = (2.0, 8.0)  #: spike height
    duplicate_faces: tuple[int, int] = (3, 12)
    degenerate_faces: tuple[int, int] = (3, 12)
    decimate_faces: int = 0  #: > 0: quadric-decimate each scan to this many faces


@dataclass
class KeypointConfig:
    noise_mm: float = 2.0  #: Gaussian noise sigma on each coordinate of each keypoint


@dataclass
class StudioConfig:
    """Everything ``dhmlite synth`` needs; ``seed`` fixes every random draw."""

    seed: int = 0
    name: str = "studio"
    workers: int = 0  #: scan worker processes (0: one per CPU core)
    template: TemplateConfig = field(default_factory=TemplateConfig)
    subject: SubjectConfig = field(default_factory=SubjectConfig)
    poses: PoseConfig = field(default_factory=PoseConfig)
    scans: ScanConfig = field(default_factory=ScanConfig)
    keypoints: KeypointConfig = field(default_factory=KeypointConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def digest(self, *sections: str) -> str:
        """A short hash of the settings (of the named sections only, if given)."""
        d = self.to_dict()
        if sections:
            d = {k: d[k] for k in sections}
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


def _merge(obj, values: dict, where: str):
    """Set the fields of dataclass ``obj`` from ``values`` (nested), checking names and types."""
    fields = {f.name: f for f in dataclasses.fields(obj)}
    for key, val in values.items():
        if key not in fields:
            raise InputError(f"unknown setting {key!r} (known: {', '.join(fields)})", where)
        cur = getattr(obj, key)
        if dataclasses.is_dataclass(cur):
            if not isinstance(val, dict):
                raise InputError(f"[{key}] must be a table", where)
            _merge(cur, val, f"{where} [{key}]")
            continue
        if isinstance(cur, tuple):
            if not isinstance(val, list | tuple) or len(val) != len(cur):
                raise InputError(f"{key} must be a list of {len(cur)} numbers, got {val!r}", where)
            lo, hi = (type(cur[0])(v) for v in val)
            if lo > hi:
                raise InputError(f"{key}: the range [{lo}, {hi}] is reversed", where)
            setattr(obj, key, (lo, hi))
        elif isinstance(cur, bool):
            if not isinstance(val, bool):
                raise InputError(f"{key} must be true or false, got {val!r}", where)
            setattr(obj, key, val)
        elif not isinstance(cur, int | float | str):
            setattr(obj, key, val)
        else:
            try:
                new = type(cur)(val)
            except (TypeError, ValueError):
                raise InputError(f"{key} must be a {type(cur).__name__}, got {val!r}", where) from None
            if isinstance(cur, int) and new != val:
                raise InputError(f"{key} must be an integer, got {val!r}", where)
            setattr(obj, key, new)


def load_config(path: str | os.PathLike | None = None, quick: bool = False,
                seed: int | None = None) -> StudioConfig:
    """The studio's settings: ``studio.toml``, then ``quick.toml`` if ``quick``, then the
    file at ``path``, then ``seed``."""
    cfg = StudioConfig()
    _merge(cfg, read_toml(HERE / "studio.toml"), str(HERE / "studio.toml"))
    if quick:
        _merge(cfg, read_toml(HERE / "quick.toml"), str(HERE / "quick.toml"))
    if path is not None:
        _merge(cfg, read_toml(Path(path)), str(path))
    if seed is not None:
        cfg.seed = int(seed)
    validate_config(cfg)
    return cfg


def config_from_dict(values: dict, where: str = "studio config") -> StudioConfig:
    """The :class:`StudioConfig` that :meth:`StudioConfig.to_dict` gave ``values`` (e.g. the
    ``"config"`` a studio stores in ``truth/subject.json``), checked; its digest is the
    original's."""
    cfg = StudioConfig()
    _merge(cfg, values, where)
    return validate_config(cfg)


def validate_config(cfg: StudioConfig) -> StudioConfig:
    """Raise :class:`InputError` for settings out of range."""
    def need(ok, msg):
        if not ok:
            raise InputError(msg, "studio config")

    need(cfg.poses.n_train >= 1, "poses.n_train must be >= 1")
    need(cfg.poses.n_test_sequences >= 0, "poses.n_test_sequences must be >= 0")
    need(cfg.poses.n_val_sequences >= 0, "poses.n_val_sequences must be >= 0")
    need(cfg.poses.keep_every >= 1, "poses.keep_every must be >= 1")
    need(cfg.poses.sequence_frames[0] >= 3, "poses.sequence_frames must be >= 3")
    need(cfg.template.target_verts >= 500, "template.target_verts must be >= 500")
    need(0.3 <= cfg.scans.spacing_mm <= 5.0, "scans.spacing_mm must lie in [0.3, 5]")
    need(0.0 <= cfg.scans.holes[0] and cfg.scans.holes[1] < 0.5, "scans.holes must lie in [0, 0.5)")
    need(cfg.scans.fragments[0] >= 0, "scans.fragments must be >= 0")
    need(cfg.keypoints.noise_mm >= 0, "keypoints.noise_mm must be >= 0")
    for name in ("bone_length", "finger_thickness", "palm_width"):
        need(0 <= getattr(cfg.subject, name) < 0.5, f"subject.{name} must lie in [0, 0.5)")
    return cfg
