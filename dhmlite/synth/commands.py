"""``dhmlite synth``: the synthetic subject studio on the command line."""

from __future__ import annotations

import json
import time

from dhmlite.checks import check_positive_int

HELP = """Write a synthetic subject whose truth is known: a procedural template hand
(hand_model/, DeepHandMesh layout), keypoints/<id>.pts (21 noisy joint positions),
scans/raw/<id>.ply (hand + forearm, re-meshed, with noise, holes, fragments, spikes,
duplicate and degenerate faces), manifest.json (train library + test sequences) and
truth/ (true meshes in the template's topology, true rotations, bone lengths), and the
test and validation sequences at the full frame rate, keypoints only (every frame, not
only the kept ones with scans): truth/sequences.npz and keypoints/sequences/<sequence>.npy
and .jsonl (a stream `dhmlite decode --keypoints -` reads, nominally 30 frames a second).

The full dataset (1070 training poses, 11 test sequences, ~148 test frames, 1 mm scans)
takes minutes; --quick makes a small one (60 poses, 3 sequences, 2 mm scans) in well
under a minute. The same seed and settings give the same files. Rerunning into the same
folder with the same settings keeps the scans already written (restartable).

--sequences-only adds the full-rate sequences to a studio written before they existed,
changing nothing else: every draw is re-derived from the config in OUT/truth/subject.json
and checked against OUT/truth/poses.npz first (exit 2, naming the difference, if they
disagree).

examples:
  dhmlite synth studio --quick
  dhmlite synth studio --seed 3 --config my_studio.toml
  dhmlite synth studio --sequences-only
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
    p.add_argument("--sequences-only", action="store_true",
                   help="only write the full-rate sequences (truth/sequences.npz, keypoints/sequences/) into the "
                        "studio OUT, re-derived from its stored config and checked against its truth; nothing "
                        "else changes (no --seed, --quick, --config)")
    p.set_defaults(func=run_synth)


def run_synth(args) -> int:
    from dhmlite.errors import InputError
    from dhmlite.synth.config import load_config
    from dhmlite.synth.studio import make_studio, write_sequences

    if args.sequences_only:
        given = [f for f, v in (("--seed", args.seed), ("--quick", args.quick or None),
                                ("--config", args.config), ("--workers", args.workers)) if v is not None]
        if given:
            raise InputError(f"{', '.join(given)} cannot be given with it: the studio's own stored config is used",
                             "--sequences-only")
        t = time.perf_counter()
        summary = write_sequences(args.out)
        summary["seconds"] = round(time.perf_counter() - t, 1)
        print(json.dumps(summary))
        return 0
    cfg = load_config(args.config, quick=args.quick, seed=args.seed)
    if args.workers is not None:
        cfg.workers = check_positive_int(args.workers, "--workers")
    t = time.perf_counter()
    summary = make_studio(args.out, cfg, progress=not getattr(args, "quiet", False))
    summary["seconds"] = round(time.perf_counter() - t, 1)
    print(json.dumps(summary))
    return 0
