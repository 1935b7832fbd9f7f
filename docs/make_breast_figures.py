"""The breast workflow's gallery figures: a Livewire contour on a slice of a reconstructed
simulated scan, and the plan's evaluation (like Tang's Fig. 12).

    python docs/make_breast_figures.py     # writes docs/gallery/breast_segmentation.png, breast_plan.png
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from niuts_daemon.planning.evaluate import evaluate, figure
from niuts_daemon.planning.phantom import Ellipsoid, linear_scan
from niuts_daemon.planning.plan import PlanParams, make_plan
from niuts_daemon.planning.segmentation import anchors_to_slices, segment
from niuts_daemon.volume.io import Volume
from niuts_daemon.volume.plusconfig import ReconParams
from niuts_daemon.volume.reconstruct import TrackedFrame, reconstruct

OUT = Path(__file__).resolve().parent / "gallery"


def main() -> None:
    lesion = Ellipsoid((20.0, -2.0, 300.0), (9.0, 6.5, 5.0), yaw_deg=25.0)
    scan = linear_scan(lesion, (-14.0, 10.0), seed=5)
    frames = [
        TrackedFrame(f, {("Image", "Reference"): p @ scan.image_to_probe})
        for f, p in zip(scan.frames, scan.probe_to_base, strict=True)
    ]
    g = reconstruct(
        frames, ReconParams(spacing=(0.5, 0.5, 0.5), interpolation="LINEAR", compounding="MEAN", fill_holes=True), {}
    ).grid
    vol = Volume(g.data, g.origin, g.spacing)
    anchors = lesion.boundary_points(lesion.center[2], 4, 20.0)
    seg = segment(vol, anchors_to_slices(vol, [anchors.tolist()]))
    k = int(round((lesion.center[2] - vol.origin[2]) / vol.spacing[2]))
    c = seg.contour_mm(k)
    fig, ax = plt.subplots(1, 2, figsize=(10, 4.5))
    nz, ny, nx = vol.data.shape
    ext = (vol.origin[0], vol.origin[0] + nx * vol.spacing[0], vol.origin[1], vol.origin[1] + ny * vol.spacing[1])
    ax[0].imshow(vol.data[k], cmap="gray", extent=ext, origin="lower")
    ax[0].plot(*np.vstack([c, c[:1]])[:, :2].T, color="yellow", lw=1)
    ax[0].plot(anchors[:, 0], anchors[:, 1], "r+", ms=12, mew=2)
    ax[0].set_title(f"Livewire from 4 anchors, slice z = {lesion.center[2]:.1f} mm")
    j = int(round((lesion.center[1] - vol.origin[1]) / vol.spacing[1]))
    ext2 = (vol.origin[0], vol.origin[0] + nx * vol.spacing[0], vol.origin[2], vol.origin[2] + nz * vol.spacing[2])
    ax[1].imshow(vol.data[:, j, :], cmap="gray", extent=ext2, origin="lower")
    lab = seg.labels()[:, j, :]
    ax[1].contour(lab, levels=[0.5], colors="yellow", extent=ext2, origin="lower", linewidths=1)
    ax[1].set_title(f"propagated over {len(seg.contours)} slices (section y = {lesion.center[1]:.1f} mm)")
    for a in ax:
        a.set_xlabel("base x (mm)")
    ax[0].set_ylabel("base y (mm)")
    ax[1].set_ylabel("base z (mm)")
    fig.tight_layout()
    fig.savefig(OUT / "breast_segmentation.png", dpi=80)
    contours = {kk: seg.contour_mm(kk) for kk in seg.contours}
    plan = make_plan(contours, PlanParams())
    figure(evaluate(plan, contours), OUT / "breast_plan.png")


if __name__ == "__main__":
    main()
