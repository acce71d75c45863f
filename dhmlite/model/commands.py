"""``dhmlite train`` (also the ``train`` console script): argument parsing only; the work
is :func:`dhmlite.model.train.train`."""

from __future__ import annotations

from pathlib import Path

from dhmlite.model.config import add_config_arguments, given_settings, preset

DESCRIPTION = """\
Train a personalised hand decoder on a curated subject folder. The default is dhmlite's
configuration, the best measured (docs/accuracy.md): the subject's skeleton fitted to its
keypoints; each training pose registered to its cleaned scan, and registered again after
--reregister-epoch epochs on the shape learned so far; the correctives along the
template's normals, skinned by dual quaternions; L = w_depth L_DM + L_P + 5 L_L + 4 L_S,
with L_S the 3D distance of the cleaned scan to the mesh, the forearm cut at the wrist;
the 24 poses of selection.json, 3 times per epoch in batches of 8, 20 random depth views
per pose, Adam at 3e-4, 25 epochs. `--config paper` is the paper's method
(DeepHandMesh-Lite: 60 views, Adam at 1e-3, L = L_P + L_DM + 5 L_L, LBS, keypoint poses).
Validation every epoch on the subject's validation frames (split "val", which `dhmlite
synth` writes; without one, the training frames outside the selection that have a view
bank; never a test frame) at their 4 fixed views, beside the template posed by LBS alone.
The log and run.json say which were used.

The subject needs selection.json (`curate select SUBJECT`) and a view bank for the
training frames and the held-out frames (`curate render SUBJECT`).

Writes RUN/ (default runs/<subject>): run.json and config.toml (settings and code
version), checkpoints/best.pt and last.pt (atomic; --resume continues from last.pt and
loses at most the epoch in progress), log.csv (every loss term per step), val.csv and
val_curve.png.

Settings: --config FILE (TOML/YAML), --set KEY=VALUE, or one flag per setting (below).

Several processes (CPU: gloo; GPUs: NCCL), each taking its share of every batch:
  torchrun --standalone --nproc_per_node=2 -m dhmlite train SUBJECT --out RUN

Examples:
  dhmlite train studio --out runs/studio
  dhmlite train studio --quick --out runs/quick
  dhmlite train studio --frames all --depth-mask intersection --out runs/all-inter
  dhmlite train studio --correctives identity --set lr=1e-4 --out runs/id
  dhmlite train studio --out runs/studio --resume
"""


def register(sub, formatter):
    p = sub.add_parser("train", help="train a decoder on a curated subject (dhmlite's configuration; --config paper: the paper's)",
                       description=DESCRIPTION, formatter_class=formatter)
    p.add_argument("subject", type=Path, help="subject folder (with selection.json and views/)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default: runs/<subject name>)")
    p.add_argument("--quick", action="store_true",
                   help="few views, small maps, few epochs (configs/quick.toml): a demo in under 2 minutes")
    p.add_argument("--resume", nargs="?", const=True, default=False, metavar="CHECKPOINT",
                   help="continue the run in --out from checkpoints/last.pt (or from CHECKPOINT) with the run's "
                        "own settings; --epochs N raises its epochs to extend it, --device and --threads may "
                        "change, any other setting given must equal the run's")
    p.add_argument("--overwrite", action="store_true", help="replace a run already in --out")
    add_config_arguments(p)
    p.set_defaults(func=run_train)


def run_train(args) -> int:
    from dhmlite.model.train import train

    # only the settings given count: on --resume they are checked against the run's
    given = given_settings(args, [("--quick", preset("quick"))] if args.quick else [])
    resume = args.resume if args.resume is True or args.resume is False else Path(args.resume)
    result = train(args.subject, None, args.out, resume=resume, overwrite=args.overwrite,
                   quiet=getattr(args, "quiet", False), given=given)
    if result.folder is not None and result.rank == 0:
        key = next(iter(next(iter(result.baselines.values()), {})), None)
        base_txt = ", ".join(f"{k} {v[key]:.4g}" for k, v in result.baselines.items())
        print(f"{result.folder}: best validation {result.best:.4g} at epoch {result.best_epoch}"
              + (f" ({base_txt})" if base_txt else "")
              + f"; {sum(result.epoch_seconds):.0f} s for {len(result.epoch_seconds)} epochs")
    return 0
