"""Compare simulated phoxi scans with the real PhoXi scans in ../shared/real/phoxi: hole fraction, flat-area
noise and shadow side/width on the bin interior.  python benchmarks/phoxi_compare.py"""
import numpy as np, cv2, sys

def stats(depth, objmask, f=552.5):
    """depth (H,W) metres along axis, NaN = hole; objmask (H,W) bool."""
    H, W = depth.shape
    hole = ~np.isfinite(depth)
    # flat-area noise: 9x9 windows, plane fit residual std; take windows fully valid, no objects, 10th percentile
    stds, zs = [], []
    v, u = np.mgrid[0:9, 0:9]
    A = np.column_stack([u.ravel(), v.ravel(), np.ones(81)])
    for r in range(0, H - 9, 6):
        for c in range(0, W - 9, 6):
            w = depth[r:r+9, c:c+9]
            if not np.isfinite(w).all() or objmask[r:r+9, c:c+9].any():
                continue
            coef, res, *_ = np.linalg.lstsq(A, w.ravel(), rcond=None)
            stds.append(np.std(w.ravel() - A @ coef)); zs.append(w.mean())
    stds, zs = np.array(stds), np.array(zs)
    # flattest 25% of windows (floor, not edges or curved walls)
    keep = stds <= np.percentile(stds, 25)
    sigma = float(np.median(stds[keep])); z = float(np.median(zs[keep]))
    # shadow runs: holes directly right (+u) of object pixels
    runs = []
    for r in range(H):
        row_obj, row_hole = objmask[r], hole[r]
        c = 0
        while c < W - 1:
            if row_obj[c] and not row_hole[c] and row_hole[c + 1] and not row_obj[c + 1]:
                n = 0
                while c + 1 + n < W and row_hole[c + 1 + n] and not row_obj[c + 1 + n]:
                    n += 1
                if n < 60:
                    runs.append(n)
                c += n + 1
            else:
                c += 1
    left = []
    for r in range(H):
        row_obj, row_hole = objmask[r], hole[r]
        for c in range(1, W):
            if row_obj[c] and not row_hole[c] and row_hole[c - 1] and not row_obj[c - 1]:
                n = 0
                while c - 1 - n >= 0 and row_hole[c - 1 - n] and not row_obj[c - 1 - n]:
                    n += 1
                if n < 60:
                    left.append(n)
    return dict(hole=float(hole.mean()), sigma=sigma, z=z, sigma_1m=sigma / z**2,
                shadow_right_px=float(np.median(runs)) if runs else 0, n_right=len(runs),
                shadow_left_px=float(np.median(left)) if left else 0, n_left=len(left))


def main():
    from pathlib import Path

    from binseg.simulation import simulate_scene

    real = Path(__file__).resolve().parents[2] / "shared" / "real" / "phoxi"
    for i in range(3):
        d = np.load(real / f"depth_{i}.npy")[:, :, 0].astype(np.float64)
        d[d == 0] = np.nan
        m = cv2.imread(str(real / f"segmask_{i}.png"), 0) > 127
        crop = (slice(60, 320), slice(60, 470))  # the bin interior of the real scans
        print("real", i, {k: round(v, 5) if isinstance(v, float) else v for k, v in stats(d[crop], m[crop]).items()})
    for seed in range(2):
        s = simulate_scene(bin="flat_tub", workpiece="random", num_parts=25, noise="phoxi", seed=seed,
                           resolution=512, scans_per_scene=1, camera_height=0.86)[0]
        pose = np.asarray(s.meta["camera"]["T_world_from_cam"])
        z = ((s.points.reshape(-1, 3).astype(np.float64) - pose[:3, 3]) @ pose[:3, :3])[:, 2].reshape(512, 512)
        f, inner = s.meta["camera"]["intrinsics"]["fx"], s.meta["bin"]["inner_size"]
        u, v = int(f * inner[0] / 2 / 0.84), int(f * inner[1] / 2 / 0.84)
        crop = (slice(256 - v + 5, 256 + v - 5), slice(256 - u + 5, 256 + u - 5))
        r = stats(z[crop], (s.instances > 0)[crop], f)
        print("sim ", seed, {k: round(v, 5) if isinstance(v, float) else v for k, v in r.items()})


if __name__ == "__main__":
    main()
