"""``dhmlite synth``: the synthetic subject studio on the command line."""

from __future__ import annotations

import json
import time

from dhmlite.checks import check_positive_int

HELP = """Write a synthetic subject whose truth is known: a procedural template hand
(hand_model/, DeepHandMesh layout), keypoints/<id>.pts (21 noisy joint positions),
scans/raw/<id>.ply (hand + forearm, re-meshed, with noise, holes, fragments, spikes,
duplicate and degenerate faces), manifest.json (train library + test sequences) and
truth/ (true meshes in the template's topology, true rotations, bone lengths).

The full dataset (1070 training poses, 11 test sequences, ~148 test frames, 1 mm scans)
takes minutes; --quick makes a small one (60 poses, 3 sequences, 2 mm scans) in well
under a minute. The same seed and settings give the same files. Rerunning into the same
folder with the same settings keeps the scans already written (restartable).

examples:
  dhmlite synth studio --quick
  dhmlite synth studio --seed 3 --config my_studio.toml
"""


def register(subparsers, formatter_class) -> None:
    p = subparsers.add_parser("synth", help="write a synthetic subject (the embedded default dataset)",
                              description=HELP, formatter_class=formatter_class)
    p.add_argument("out", metavar="OUT", help="subject folder to write")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: the config's, 0)")
    p.add_argument("--quick", action="store_true", help="a small dataset for tests and the demo")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML file overriding dhmlite/synth/studio.toml (see dhmlite/synth/config.py)")
    p.add_argument("--workers", type=int, default=None, help="scan worker processes (default: CPU cores)")
    p.set_defaults(func=run_synth)


def run_synth(args) -> int:
    from dhmlite.synth.config import load_config
    from dhmlite.synth.studio import make_studio

    cfg = load_config(args.config, quick=args.quick, seed=args.seed)
    if args.workers is not None:
        cfg.workers = check_positive_int(args.workers, "--workers")
    t = time.perf_counter()
    summary = make_studio(args.out, cfg, progress=not getattr(args, "quiet", False))
    summary["seconds"] = round(time.perf_counter() - t, 1)
    print(json.dumps(summary))
    return 0
