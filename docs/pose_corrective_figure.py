"""Draw README's "where the pose corrective helps" figure.

    python docs/pose_corrective_figure.py STUDIO FULL_RUN IDENTITY_RUN OUT.png

On the studio's test frames, at the true poses: the top row is how far the truth's pose
effects move each vertex (``dhmlite.synth.gap.pose_effects``, mean over the frames); the
bottom row is the identity-only run's per-vertex error less the full run's (positive, red:
the full model is closer to the truth). Both on the template at rest, from the four fixed
sides.
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("studio")
    ap.add_argument("full", help="run folder (or checkpoint) with both correctives")
    ap.add_argument("identity", help="run folder (or checkpoint) with the identity corrective only")
    ap.add_argument("out", help="PNG to write")
    a = ap.parse_args(argv)

    from matplotlib import pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    from dhmlite.evaluate.protocol import (
        decode_all,
        load_true_poses,
        load_truth_meshes,
        render_values,
        side_cameras,
        template_keypoints,
        test_frames,
        vertex_errors,
    )
    from dhmlite.io import load_subject
    from dhmlite.model.run import load_run
    from dhmlite.synth.gap import pose_effects

    subj = load_subject(a.studio)
    frames = test_frames(subj)
    ids = [f.id for f in frames]
    q, root = load_true_poses(subj, ids)
    full, ident = load_run(a.full), load_run(a.identity)
    truth = load_truth_meshes(frames, full.n_verts)
    effect = pose_effects(subj.root, ids, truth).mean(0)
    gain = (vertex_errors(decode_all(ident, q, root), truth)
            - vertex_errors(decode_all(full, q, root), truth)).mean(0)
    hand = full.hand()
    cams = side_cameras(template_keypoints(hand), 300, points=hand.verts)
    names = ("top (back)", "bottom (palm)", "left (thumb side)", "right (little finger)")
    g = float(np.percentile(np.abs(gain), 99))
    rows = ((effect, 0.0, float(np.percentile(effect, 99)), "magma",
             f"the truth's pose effects\nmean {effect.mean():.2f} mm"),
            (gain, -g, g, "RdBu_r", f"identity only less full\nmean {gain.mean():+.4f} mm"))
    fig, axes = plt.subplots(2, 4, figsize=(11, 6.2), dpi=80, squeeze=False)
    for r, (vals, lo, hi, cmap, label) in enumerate(rows):
        imgs = render_values(hand.verts, hand.faces, cams, vals, lo, hi, cmap)
        for c in range(4):
            axes[r, c].imshow(imgs[c])
            axes[r, c].set_xticks([])
            axes[r, c].set_yticks([])
            if r == 0:
                axes[r, c].set_title(names[c], fontsize=9)
        axes[r, 0].set_ylabel(label, fontsize=9)
        cax = fig.add_axes((0.92, 0.53 - 0.46 * r, 0.012, 0.36))
        fig.colorbar(ScalarMappable(Normalize(lo, hi), cmap), cax=cax).set_label("mm", fontsize=8)
    fig.suptitle("at the true poses of the test frames, mean per vertex, on the template at rest", fontsize=10)
    fig.subplots_adjust(left=0.05, right=0.9, bottom=0.03, top=0.9, wspace=0.04, hspace=0.08)
    fig.savefig(a.out)
    print(f"{a.out}: pose effects mean {effect.mean():.3f} mm; gain mean {gain.mean():+.4f} mm, "
          f"correlation with the effects {np.corrcoef(effect, gain)[0, 1]:.2f}")


if __name__ == "__main__":
    main()
