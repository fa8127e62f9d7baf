"""Plain helpers shared by several test modules (fixtures live in conftest.py)."""

import json

import numpy as np

from reflectdepth import io

W, H = 96, 64


def bundle_with_predict(model, path, predict):
    """A copy of the weights bundle ``model`` at ``path`` whose JSON's ``"predict"`` entry is
    ``predict`` (the bundle's own prediction defaults); returns ``path``."""
    config = json.loads(model.with_suffix(".json").read_text())
    config["predict"] = predict
    path.write_bytes(model.read_bytes())
    path.with_suffix(".json").write_text(json.dumps(config))
    return path


def write_dataset(root, num=3, heights=True, seed=0):
    """A tiny dataset in the DESIGN §4 layout: a wall above a level water plane."""
    rng = np.random.default_rng(seed)
    for sub in ("rgb", "depth", "mask", "splits"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    cameras, names = {}, []
    fy, cy = 0.58 * W, (H - 1) / 2
    rows = np.arange(H, dtype=np.float64)[:, None]
    for i in range(num):
        name = f"s{i:02d}"
        d = 1.5 + i
        wall = 8.0 + 4 * i
        depth = np.where(rows > cy, d * fy / np.maximum(rows - cy, 1e-9), wall) * np.ones((1, W))
        depth = depth.astype(np.float32)
        mask = np.broadcast_to(rows > cy, (H, W)).copy()
        image = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        io.write_image_png(root / "rgb" / f"{name}.png", image)
        io.write_npy(root / "depth" / f"{name}.npy", depth)
        io.write_mask_png(root / "mask" / f"{name}.png", mask)
        K = [[0.58 * W, 0, (W - 1) / 2], [0, fy, cy], [0, 0, 1]]
        entry = {"K": K, "plane": {"normal": [0, 1, 0], "distance": d}}
        if heights:
            entry["camera_height"] = d
        cameras[name] = entry
        names.append(name)
    (root / "cameras.json").write_text(json.dumps(cameras))
    (root / "splits" / "test.txt").write_text("\n".join(names) + "\n")
    (root / "splits" / "train.txt").write_text("")
    return names


def texture_lookup(tex: np.ndarray, a: np.ndarray, b: np.ndarray, spacing: float) -> np.ndarray:
    """Bilinear, periodic lookup of a (3, n, n) texture at world coordinates (a, b)."""
    n = tex.shape[1]
    fa, fb = a / spacing, b / spacing
    i0, j0 = np.floor(fa).astype(int), np.floor(fb).astype(int)
    wa, wb = fa - i0, fb - j0
    out = np.zeros((3, *a.shape), np.float32)
    for di, wi in ((0, 1 - wa), (1, wa)):
        for dj, wj in ((0, 1 - wb), (1, wb)):
            out += tex[:, (j0 + dj) % n, (i0 + di) % n] * (wi * wj)
    return out


def level_camera_sample(
    image: np.ndarray, depth: np.ndarray, water: np.ndarray, K: np.ndarray, name: str
) -> dict:
    """A dataset-style sample (tensors) of a level camera one unit above the water plane:
    ``image`` (3, H, W) in [0, 1], ``depth`` and ``water`` (H, W), ``K`` (3, 3)."""
    import torch

    return {
        "image": torch.from_numpy(np.ascontiguousarray(image)).float(),
        "depth": torch.from_numpy(depth)[None].float(),
        "mask": torch.from_numpy(water.astype(np.float32))[None],
        "K": torch.from_numpy(K).float(),
        "plane_normal": torch.tensor([0.0, 1.0, 0.0]),
        "plane_distance": torch.tensor(1.0),
        "has_plane": torch.tensor(True),
        "camera_height": torch.tensor(1.0),
        "name": name,
    }
