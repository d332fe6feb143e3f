#!/usr/bin/env python3
"""Coverage of a fitted volume's 68% intervals against a known truth.

    python3 scripts/coverage.py VOLUME.h5 TRUTH.h5 [DATASET]

TRUTH.h5 holds /density (z, y, x) at the fit's resolution or an integer multiple of
it (averaged down in blocks, which keeps optical depth per length). Prints one JSON
line: the share of voxels whose true density lies in [density_lo, density_hi], over
all voxels and over the visible ones: true density above 1% of its peak and true
optical depth in front of the voxel (toward the front-view observer at +z) below 1;
where the file has them (issue 28), the same for [density_lo95, density_hi95] and
both over the denser half (true density above its median), as `nebula3d bench
coverage` counts them.
"""
import json, sys
import h5py, numpy as np

def main():
    vol, truth = sys.argv[1], sys.argv[2]
    key = sys.argv[3] if len(sys.argv) > 3 else "density"
    with h5py.File(vol, "r") as f:
        lo, hi, fit = f["density_lo"][()], f["density_hi"][()], f["density"][()]
        h = float(f.attrs["voxel_size"]); kappa = float(f.attrs["kappa"])
    with h5py.File(truth, "r") as f:
        t = f[key][()].astype(np.float64)
    k = t.shape[0] // fit.shape[0]
    if k > 1:
        nz, ny, nx = fit.shape
        t = t.reshape(nz, k, ny, k, nx, k).mean(axis=(1, 3, 5))
    inside = (t >= lo) & (t <= hi)
    # Optical depth in front of each voxel: the voxels at larger z (toward +z).
    tau = t * kappa * h
    front = np.cumsum(tau[::-1], axis=0)[::-1] - tau
    visible = (t > 0.01 * t.max()) & (front < 1.0)
    out = {
        "all": float(inside.mean()),
        "visible": float(inside[visible].mean()) if visible.any() else None,
        "visible_voxels": int(visible.sum()),
        "median_relative_width_visible": float(np.median(((hi - lo) / np.maximum(fit, 1e-30))[visible])) if visible.any() else None,
        "rel_error_visible": float(np.median((np.abs(fit - t) / np.maximum(t, 1e-30))[visible])) if visible.any() else None,
    }
    with h5py.File(vol, "r") as f:
        if "density_lo95" in f:
            lo95, hi95 = f["density_lo95"][()], f["density_hi95"][()]
            in95 = (t >= lo95) & (t <= hi95)
            dense = t > np.median(t)
            out["all95"] = float(in95.mean())
            out["dense68"] = float(inside[dense].mean())
            out["dense95"] = float(in95[dense].mean())
            out["visible95"] = float(in95[visible].mean()) if visible.any() else None
    print(json.dumps(out))

main()
