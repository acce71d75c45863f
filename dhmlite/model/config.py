"""Training settings: one typed dataclass, read from TOML or YAML, overridable per field.

Precedence (later wins): the defaults below (the best configuration measured, beyond the
paper; ``--config paper`` is the paper's own) < a preset
(``--quick`` loads ``configs/quick.toml``) < ``--config FILE`` < ``--set key=value`` and
the per-field flags (``--lr 1e-4``). Files are flat tables of the field names below (an
optional ``[train]`` table is read the same way). An unknown key or a value of the wrong
type raises :class:`~dhmlite.errors.InputError` naming the key and the file.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field, fields
from pathlib import Path

from dhmlite.errors import InputError
from dhmlite.io.atomic import atomic_open
from dhmlite.io.files import parse_toml, read_text
from dhmlite.model.options import (
    CORRECTIVES,
    DEPTH_MASKS,
    OFFSETS,
    POSE_INPUTS,
    POSE_SUPPORTS,
    SKELETONS,
    SKINNING_METHODS,
)

CONFIG_DIR = Path(__file__).parent / "configs"

#: The allowed values of the string settings; the model's own come from the modules that
#: implement them (the decoder's, the depth loss's), so a new one is added in one place.
CHOICES = {
    "frames": ("selection", "all", "random"),
    "depth_mask": DEPTH_MASKS,
    "correctives": CORRECTIVES,
    "skinning": SKINNING_METHODS,
    "pose_input": POSE_INPUTS,
    "pose_support": POSE_SUPPORTS,
    "offsets": OFFSETS,
    "skeleton": SKELETONS,
    "refine_pose": ("none", "root", "full"),
    "wrist_cut": ("none", "template", "joint"),
    "pose_init": ("keypoints", "scan", "truth"),
    "register_skinning": SKINNING_METHODS,
    "register_start": ("closed", "fit"),
    "val_pose_init": ("train", "keypoints", "scan"),
    "scan_cut": ("joint", "template"),
    "device": None,  # "auto", "cpu", "cuda", "cuda:1", ...
}


def _f(default, help: str):
    return field(default=default, metadata={"help": help})


@dataclass
class TrainConfig:
    """How to train a decoder. The defaults are the best configuration measured on the studio
    (docs/accuracy.md); ``configs/paper.toml`` (``--config paper``) is the paper's."""

    # ------------------------------------------------------------- data
    frames: str = _f("selection", "training frames: 'selection' (selection.json), 'all' training frames, "
                     "or 'random' (n_random of them, drawn with seed)")
    n_random: int = _f(24, "how many random training frames when frames = 'random'")
    repeats: int = _f(3, "times each training frame appears per epoch (24 x 3 = 72 items)")
    batch_size: int = _f(8, "items per optimisation step (the global batch, over all processes)")
    views: int = _f(20, "random views per item per step, drawn from the frame's view bank")
    forearm_cone: float = _f(0.0, "leave out training views within this many degrees of looking up the "
                             "forearm at the wrist (0 = keep all, the paper); see ViewBankSource")
    stride: int = _f(1, "use every stride-th pixel of the view bank's depth maps (1 = full size)")
    val_frames: int = _f(0, "validation frames to use, evenly spaced (0 = all): the subject's 'val' split, "
                         "else its unselected training frames with a view bank; never a test frame")
    skeleton: str = _f("fit", "the template's rest joints: 'mean' (the paper: the bind skeleton re-proportioned to "
                       "the mean bone lengths of the training frames' keypoints, which noise makes too long) "
                       "or 'fit' (beyond the paper: the subject's skeleton fitted to those keypoints, pose and "
                       "skeleton alternated, the palm's layout included, the template's hand frame kept "
                       "(wrist to middle finger's base, the palm's plane); dhmlite.pose.skeleton; where the "
                       "keypoints came from `curate keypoints`, the skeleton they were read off, palm width "
                       "included: SUBJECT/keypoints_report.json)")
    # ------------------------------------------------------------- model
    correctives: str = _f("both", "'both' (identity + pose), 'identity' only, or 'none' (LBS only)")
    skinning: str = _f("dqs", "skinning method: 'lbs' or 'dqs'")
    code_dim: int = _f(32, "length of the identity code alpha")
    hidden: int = _f(256, "hidden width of the corrective MLPs")
    init_scale: float = _f(1e-3, "std of the corrective MLPs' last-layer initial weights")
    pose_input: str = _f("relative", "what the pose MLP reads: 'absolute' (the 88 canonical quaternions, the "
                         "paper) or 'relative' (beyond the paper, as SMPL's pose blend shapes: less the rest "
                         "pose's, the wrist's rotation left out, and the corrective zero at the rest pose)")
    pose_scale: float = _f(10.0, "factor on the pose MLP's input (1 = the paper): joint rotations move the "
                           "quaternions by tenths, so at 1 the pose-dependent part of its hidden units is small")
    pose_support: str = _f("global", "which joints a vertex's pose offset reads: 'global' (all of them, the paper) or "
                           "'joints' (beyond the paper, as STAR's sparse pose correctives: only the joints whose "
                           "bones its skinning weights follow, so a frame with a straight finger pins that finger's "
                           "rest shape; needs pose_input 'relative')")
    offsets: str = _f("normal", "how the correctives move a vertex: 'free' (any direction, the paper) or 'normal' "
                      "(beyond the paper: along the template's rest vertex normal only, one number a vertex; "
                      "no depth map sees a vertex slide along the skin, so free offsets drift where "
                      "nothing holds them)")
    # ------------------------------------------------------------- loss
    depth_mask: str = _f("agree", "depth-loss pixels: 'union' (silhouette-aware, the paper), "
                         "'intersection' (DeepHandMesh's), or 'agree' (beyond the paper: both foreground and "
                         "within depth_agree_mm of each other; no silhouettes, whose union optimum on rough "
                         "scans is a fatter hand, docs/accuracy.md)")
    depth_agree_mm: float = _f(2.0, "mm, depth_mask = 'agree': the largest depth difference of a pixel that counts")
    wrist_mask: bool = _f(True, "mask the forearm out of the ground-truth depth (morphological opening)")
    wrist_kernel: int = _f(13, "side of the wrist mask's opening in view-bank pixels (the paper: 13 at "
                           "256x256); divided by stride (and kept odd) on subsampled maps")
    wrist_cut: str = _f("joint", "leave the forearm out of L_DM by geometry (beyond the paper): the prediction's "
                        "and the ground truth's pixels beyond the wrist plane (normal: the posed wrist joint's "
                        "axis toward the forearm) are dropped, so stretching down the forearm earns nothing. "
                        "'template': the plane through the template's farthest vertex along that axis (where "
                        "the mesh ends); 'joint': through the wrist joint; 'none': off (the paper)")
    wrist_cut_offset: float = _f(0.0, "mm, moves the wrist_cut plane along the forearm axis (> 0: toward the elbow)")
    w_depth: float = _f(2.5, "weight of L_DM (the paper: 1, with depth_mask = 'union', whose silhouette pixels "
                        "cost hundreds of mm each; 'agree' counts millimetres). 10 before 0.2.10: beside the "
                        "scan terms, a lighter depth term leaves the hand less fat (docs/accuracy.md)")
    w_penetration: float = _f(1.0, "weight of L_P")
    w_laplacian: float = _f(5.0, "weight of L_L (the paper's lambda)")
    w_scan: float = _f(4.0, "weight of L_S (beyond the paper): the mean squared point-to-plane distance, mm^2, of "
                       "scan_points points of each training frame's cleaned scan (scans/clean/<id>.ply) to the "
                       "predicted mesh, those beyond the wrist plane (wrist_cut's, else the wrist joint's) and "
                       "those farther than scan_max_mm left out. The depth maps' first-hit raycast of a rough "
                       "scan is biased toward the camera; the scan's points are not. 0 = off, the paper")
    scan_points: int = _f(2000, "points sampled (evenly by area, fixed seed) on each training frame's cleaned scan for L_S")
    scan_cut: str = _f("joint", "L_S leaves out the scan's points beyond this plane (normal: the posed wrist joint's "
                       "axis toward the forearm): 'joint' through the wrist joint, 'template' through the "
                       "template's farthest vertex along it (where the mesh ends: the wrist's stump is fitted "
                       "too)")
    scan_max_mm: float = _f(5.0, "L_S leaves out scan points farther than this from the predicted mesh, mm")
    w_scan_reverse: float = _f(4.0, "weight of L_S's other direction (beyond the paper): the mean squared "
                               "point-to-plane distance, mm^2, of the predicted mesh's vertices to their nearest "
                               "of scan_reverse_points vertices of the cleaned scan (along that point's normal), "
                               "those beyond L_S's plane, farther than scan_max_mm or facing another way left "
                               "out. L_S and the 'agree' depth mask pull the mesh onto the scan where there is "
                               "scan; this pulls back skin that sticks out where there is none. 0 = off")
    scan_reverse_points: int = _f(8000, "cleaned-scan vertices (a fixed random subset) per training frame for "
                                  "w_scan_reverse")
    w_pose_offset: float = _f(0.0, "weight of a prior on the pose corrective (beyond the paper): its mean "
                              "squared offset, mm^2. With 24 poses the pose MLP can learn each training "
                              "frame's residual by heart (pose error, scan noise) instead of what poses "
                              "do to the skin; the prior keeps it to what the depth maps of many frames "
                              "agree on. 0 = off, the paper")
    w_tangential: float = _f(0.0, "weight of a prior on the correctives' tangential part (beyond the paper): the "
                             "mean squared component of identity + pose corrective along the template's rest "
                             "surface (perpendicular to its vertex normals), mm^2. No depth map sees a vertex "
                             "slide along the skin, so without it nothing keeps the vertices in their places "
                             "on it. 0 = off, the paper")
    # ------------------------------------------------------------- pose refinement
    pose_init: str = _f("scan", "the training frames' poses: 'keypoints' (solved from the keypoints, the "
                        "paper) or 'scan' (beyond the paper: those poses registered to each frame's cleaned scan "
                        "once before training, dhmlite.register, cached in RUN/poses/; a frame whose scan does "
                        "not fit keeps its keypoint pose, with a warning), or 'truth' (a studio subject's true poses, "
                        "truth/poses.npz: a rung of the accuracy ladder, docs/accuracy.md, not a method). "
                        "Validation and test frames keep their keypoint poses")
    register_skinning: str = _f("dqs", "how pose_init = 'scan' poses the template while it registers it: 'lbs' "
                                "or 'dqs' (as the decoder skins, `skinning`)")
    register_start: str = _f("fit", "where pose_init = 'scan' (and val_pose_init's 'scan') starts each frame's "
                             "registration: 'closed' (the keypoints' closed-form solve, the paper's) or 'fit' (the "
                             "pose solver's fit to the keypoints with the hand's joint limits: the registration ends "
                             "closer to the true pose from a closer start; docs/accuracy.md)")
    register_regrid: bool = _f(True, "after each frame's registration (pose_init = 'scan', and again at "
                               "reregister_epoch), search each digit's grid about the registered pose and register "
                               "shortly from there, kept where it fits the scan better (dhmlite.register."
                               "register_frames): fingers curled in a fist, whose keypoints bunch up, start in a "
                               "wrong local minimum that the registration alone keeps, a digit 15 mm off; "
                               "docs/accuracy.md)")
    register_prior_rotation: float = _f(0.1, "the registrations' (pose_init = 'scan', reregister_epoch, "
                                        "val_pose_init's 'scan') pull of each step's joint turns toward the "
                                        "last pose, mm^2 per rad^2 (RegisterSettings.prior_rotation; 1 before "
                                        "0.2.8): a weaker pull lets the short last bones reach the scan, "
                                        "docs/accuracy.md")
    register_anatomy: float = _f(0.01, "the weight of the pose solver's anatomy rows in those registrations "
                                 "(RegisterSettings.anatomy: hinges that flex about their own axis, MCPs that do "
                                 "not twist, soft joint limits; 0 = none, before 0.2.8), mm^2 per squared row")
    val_pose_init: str = _f("train", "the validation frames' poses: 'train' (as pose_init finds the training "
                            "poses: 'scan' if it is 'scan', else 'keypoints'), 'keypoints' (solved from their "
                            "keypoints, the paper) or 'scan' (registered to their cleaned scans as the training poses are, "
                            "cached in RUN/poses/val_registered.npz; the best checkpoint is then the lowest "
                            "weighted sum of the validation terms, val_loss, the scan term among them: at poses "
                            "that fit, terms whose minimum is the true surface measure the shape, where at the "
                            "keypoints' misposed frames they measure mostly the pose)")
    reregister_epoch: int = _f(10, "after this many epochs, register the training poses to their scans again "
                               "(pose_init = 'scan'), from their poses so far, on the template with the "
                               "identity corrective learned so far, then train on (the registration's "
                               "template was the bare one: the poses absorbed some of the subject's shape). "
                               "Cached in RUN/poses/reregistered.npz. 0 (or >= epochs, or another pose_init) = off")
    refine_pose: str = _f("none", "learn a per-frame correction of each training pose with the decoder "
                          "(dhmlite/model/refine.py): 'none' (the paper), 'root' (wrist position), or "
                          "'full' (and every joint's rotation); test frames are never refined")
    refine_lr_root: float = _f(0.05, "Adam learning rate of the root corrections, mm per step")
    refine_lr_rotation: float = _f(2e-3, "Adam learning rate of the joint-rotation corrections, radians per step")
    refine_warmup: int = _f(0, "epochs at the start in which only the pose refinement learns, the decoder held "
                            "at its start (the template posed by skinning): the training poses are fitted to "
                            "their depth maps before the correctives learn from them. Counted in epochs; "
                            "0 = off")
    # ------------------------------------------------------------- optimisation
    epochs: int = _f(25, "epochs")
    lr: float = _f(3e-4, "Adam learning rate")
    seed: int = _f(0, "seed of the identity code, the initialisation, the shuffling and the views")
    device: str = _f("auto", "'auto' (cuda if available), 'cpu', 'cuda', 'cuda:N'")
    threads: int = _f(0, "torch CPU threads per process (0 = torch's default, split among processes)")
    checkpoint_every: int = _f(1, "write the last checkpoint every N epochs (and always at the end)")

    def validate(self, where: str = "config") -> TrainConfig:
        """Check ranges and choices; raise :class:`InputError` naming the key."""
        for name, choices in CHOICES.items():
            v = getattr(self, name)
            if choices is not None and v not in choices:
                raise InputError(f"{name}: expected one of {choices}, got {v!r}", where)
        if not (self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda")):
            raise InputError(f"device: expected 'auto', 'cpu' or 'cuda[:N]', got {self.device!r}", where)
        minimum = {"n_random": 1, "repeats": 1, "batch_size": 1, "views": 1, "stride": 1,
                   "val_frames": 0, "refine_warmup": 0, "reregister_epoch": 0, "scan_points": 1, "wrist_kernel": 1, "code_dim": 1, "hidden": 1, "epochs": 1, "threads": 0,
                   "checkpoint_every": 1}  # fmt: skip
        for name, lo in minimum.items():
            if getattr(self, name) < lo:
                raise InputError(f"{name}: expected an integer >= {lo}, got {getattr(self, name)!r}", where)
        if not 0 <= self.forearm_cone < 90:
            raise InputError(f"forearm_cone: expected degrees in [0, 90), got {self.forearm_cone!r}", where)
        for name in ("lr", "init_scale", "pose_scale", "refine_lr_root", "refine_lr_rotation", "scan_max_mm",
                     "depth_agree_mm"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name}: expected a number > 0, got {getattr(self, name)!r}", where)
        if self.pose_support == "joints" and self.pose_input != "relative":
            raise InputError(f"pose_support: 'joints' needs pose_input = 'relative' (each joint's rotation less "
                             f"the rest pose's), got pose_input = {self.pose_input!r}", where)
        if self.refine_warmup and self.refine_pose == "none":
            raise InputError(f"refine_warmup: {self.refine_warmup} warm-up epochs need a pose refinement "
                             "(refine_pose = 'root' or 'full')", where)
        if self.refine_warmup > self.epochs:
            raise InputError(f"refine_warmup: expected at most as many warm-up epochs as epochs ({self.epochs}), "
                             f"got {self.refine_warmup} (lower refine_warmup or raise epochs)", where)
        for name in ("w_depth", "w_penetration", "w_laplacian", "w_pose_offset", "w_tangential",
                     "register_prior_rotation", "register_anatomy"):
            if not getattr(self, name) >= 0:
                raise InputError(f"{name}: expected a number >= 0, got {getattr(self, name)!r}", where)
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def replace(self, **changes) -> TrainConfig:
        return apply_values(self, changes, "overrides")


FIELDS = {f.name: f for f in fields(TrainConfig)}


def _type_of(name: str) -> type:
    return {"str": str, "int": int, "float": float, "bool": bool}[FIELDS[name].type]


def coerce(name: str, value, where: str):
    """``value`` as the type of field ``name`` (ints are accepted for floats; nothing else
    is converted: a string where a number belongs is an error)."""
    if name not in FIELDS:
        raise InputError(f"unknown key {name!r} (known: {', '.join(FIELDS)})", where)
    t = _type_of(name)
    ok = (isinstance(value, bool) if t is bool else
          isinstance(value, (int, float)) and not isinstance(value, bool) if t is float else
          isinstance(value, int) and not isinstance(value, bool) if t is int else
          isinstance(value, str))  # fmt: skip
    if not ok:
        raise InputError(f"{name}: expected {t.__name__}, got {type(value).__name__} {value!r}", where)
    return float(value) if t is float else value


def parse_value(name: str, text: str, where: str = "--set"):
    """Parse a command-line string as field ``name``'s type (``true``/``false`` for bools)."""
    if name not in FIELDS:
        raise InputError(f"unknown key {name!r} (known: {', '.join(FIELDS)})", where)
    t = _type_of(name)
    try:
        if t is bool:
            low = text.strip().lower()
            if low not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                raise ValueError
            return low in ("true", "1", "yes", "on")
        return t(text)
    except ValueError:
        raise InputError(f"{name}: expected {t.__name__}, got {text!r}", where) from None


def apply_values(config: TrainConfig, values: dict, where: str) -> TrainConfig:
    """A copy of ``config`` with ``values`` (already typed) applied and validated."""
    typed = {k: coerce(k, v, where) for k, v in values.items()}
    return dataclasses.replace(config, **typed).validate(where)


def read_config_file(path: str | os.PathLike) -> dict:
    """The key/value table of a TOML (``.toml``) or YAML (``.yaml``/``.yml``) file."""
    path = Path(path)
    text = read_text(path, "config file not found")
    suffix = path.suffix.lower()
    if suffix == ".toml":
        obj = parse_toml(text, path)
    elif suffix in (".yaml", ".yml"):
        import yaml

        try:
            obj = yaml.safe_load(text) or {}
        except yaml.YAMLError as e:
            raise InputError(f"not valid YAML ({str(e).splitlines()[0]})", path) from None
    else:
        raise InputError("expected a .toml, .yaml or .yml file", path)
    if not isinstance(obj, dict):
        raise InputError("expected a table of settings", path)
    if set(obj) == {"train"} and isinstance(obj["train"], dict):
        obj = obj["train"]
    return obj


def load_config(*paths: str | os.PathLike, base: TrainConfig | None = None) -> TrainConfig:
    """The defaults (or ``base``) updated by each file in turn."""
    config = (base or TrainConfig()).validate("defaults")
    for p in paths:
        config = apply_values(config, read_config_file(p), str(p))
    return config


def preset(name: str) -> Path:
    """The path of a bundled preset (``paper``, ``quick``)."""
    path = CONFIG_DIR / f"{name}.toml"
    if not path.exists():
        known = sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))
        raise InputError(f"no preset {name!r} (known: {', '.join(known)})", "preset")
    return path


def parse_overrides(items: list[str] | None) -> dict:
    """``["lr=1e-4", "wrist_mask=false"]`` -> typed ``{"lr": 0.0001, "wrist_mask": False}``."""
    out = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep:
            raise InputError(f"expected key=value, got {item!r}", "--set")
        out[key] = parse_value(key, text.strip(), "--set")
    return out


def add_config_arguments(parser) -> None:
    """Add ``--config``, ``--set`` and one ``--<field>`` flag per field to ``parser``."""
    g = parser.add_argument_group("settings (defaults: the paper's configuration)")
    g.add_argument("--config", type=Path, action="append", metavar="FILE",
                   help="TOML or YAML file of settings, or a bundled preset by name: paper, quick, "
                        "refined (may be repeated; later files win)")
    g.add_argument("--set", action="append", metavar="KEY=VALUE", dest="overrides",
                   help="override one setting, e.g. --set lr=1e-4 (may be repeated)")
    for f in fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        metavar = {"bool": "BOOL", "int": "N", "float": "X", "str": "TEXT"}[f.type]
        choices = CHOICES.get(f.name)
        if choices:
            metavar = "{" + ",".join(choices) + "}"
        g.add_argument(flag, dest=f"cfg_{f.name}", metavar=metavar, default=None,
                       help=f"{f.metadata['help']} (default {f.default!r})")


def config_path(path) -> Path:
    """``--config NAME``: a file, or else a bundled preset of that name (``paper``,
    ``quick``, ``refined``)."""
    p = Path(path)
    if not p.exists() and p.suffix == "" and (CONFIG_DIR / f"{p.name}.toml").exists() and len(p.parts) == 1:
        return CONFIG_DIR / f"{p.name}.toml"
    return p


#: What a resumed run may take from the command line when given: ``epochs`` (raised, to
#: extend the run) and where it runs (``device``, ``threads``). Any other setting given with
#: ``--resume`` must equal the run's.
RESUME_MAY_CHANGE = ("epochs", "device", "threads")


@dataclass(frozen=True)
class GivenSettings:
    """The settings a command line gives, and nothing for a flag it does not give.

    ``layers``: ``(where, {name: (value, flag)})`` in the order they apply (presets such as
    ``--quick``, each ``--config`` file, then ``--set`` and the per-field flags together as
    ``"command line"``); ``value`` as read (typed when applied), ``flag`` the text that
    gave it, for messages (``--lr``, ``--set lr=1e-4``, ``--config FILE``).
    """

    layers: tuple = ()

    def apply(self, base: TrainConfig | None = None) -> TrainConfig:
        """``base`` (or the defaults) with every layer applied in turn, each validated."""
        config = (base or TrainConfig()).validate("defaults")
        for where, values in self.layers:
            config = apply_values(config, {k: v for k, (v, _) in values.items()}, where)
        return config

    def resume(self, saved: TrainConfig, where: str = "--resume") -> TrainConfig:
        """The settings of a resumed run: ``saved``, with only the given settings of
        :data:`RESUME_MAY_CHANGE` changed (``epochs`` only raised); any other given setting
        that differs from ``saved`` raises :class:`InputError` naming the flag, the run's
        value and the given one."""
        given = {}
        for src, values in self.layers:
            given.update({k: (coerce(k, v, src), flag) for k, (v, flag) in values.items()})
        for name, (value, flag) in given.items():
            old = getattr(saved, name)
            if value == old or (name in RESUME_MAY_CHANGE and (name != "epochs" or value > old)):
                continue
            how = ("; --epochs can only raise it, to extend the run" if name == "epochs" else
                   f"; only {', '.join(RESUME_MAY_CHANGE)} may change on --resume")  # fmt: skip
            raise InputError(f"{flag} gives {name} = {value!r}, but the run being resumed was trained with "
                             f"{name} = {old!r}{how} (leave the flag out to continue the run as it was, or "
                             "start a new run in another --out)", where)  # fmt: skip
        return apply_values(saved, {k: v for k, (v, _) in given.items()}, "command line")

    @classmethod
    def of(cls, config: TrainConfig, where: str = "config") -> GivenSettings:
        """Every setting of ``config`` as given (a library caller's full configuration)."""
        return cls(((where, {k: (v, f"{where}.{k}") for k, v in config.to_dict().items()}),))


def given_settings(args, presets=()) -> GivenSettings:
    """The settings an argparse namespace from :func:`add_config_arguments` gives: each
    ``(flag, path)`` of ``presets`` (``("--quick", preset("quick"))``) < ``--config`` files
    < ``--set`` < per-field flags. A flag left out gives nothing (its default is None)."""
    layers = [(str(path), {k: (v, flag) for k, v in read_config_file(path).items()}) for flag, path in presets]
    for p in getattr(args, "config", None) or []:
        path = config_path(p)
        layers.append((str(path), {k: (v, f"--config {path}") for k, v in read_config_file(path).items()}))
    items = getattr(args, "overrides", None) or []
    values = {k: (v, f"--set {item}") for item in items for k, v in parse_overrides([item]).items()}
    for name in FIELDS:
        text = getattr(args, f"cfg_{name}", None)
        if text is not None:
            flag = "--" + name.replace("_", "-")
            values[name] = (parse_value(name, text, flag), flag)
    layers.append(("command line", values))
    return GivenSettings(tuple(layers))


def config_from_args(args, base: TrainConfig | None = None) -> TrainConfig:
    """The configuration an argparse namespace from :func:`add_config_arguments` asks for:
    ``base`` (or the defaults) < ``--config`` files < ``--set`` < per-field flags."""
    return given_settings(args).apply(base)


def save_config(config: TrainConfig, path: str | os.PathLike, header: dict | None = None) -> None:
    """Write ``config`` as TOML (atomically), with ``header`` entries as a leading comment."""
    lines = [f"# {k}: {v}" for k, v in (header or {}).items()]
    for k, v in config.to_dict().items():
        if isinstance(v, bool):
            text = "true" if v else "false"
        elif isinstance(v, str):
            text = '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        else:
            text = repr(v)
        lines.append(f"{k} = {text}")
    with atomic_open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(lines) + "\n")
