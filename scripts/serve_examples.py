"""Write the example photos of ``reflectdepth serve`` (src/reflectdepth/examples/).

Three 512x256 scenes of our generator (version 1) with the demo's seed (unseen by the shipped
model), one lake, one river and one town, and ``examples.json`` with each scene's true
horizontal field of view and camera height, which the page fills in with the photo:

    python scripts/serve_examples.py [OUT]
"""

from __future__ import annotations

import sys
from pathlib import Path

from reflectdepth import DEMO_SEED, io
from reflectdepth.data.synth import render_scene

SCENES = (("lake", DEMO_SEED), ("river", DEMO_SEED + 1), ("town", DEMO_SEED))
"""(family, seed) of each example, picked by eye from the first two demo seeds."""


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    meta = {}
    for family, seed in SCENES:
        scene = render_scene(seed, 512, 256, family=family)
        name = f"{family}.png"
        io.write_image_png(out / name, scene.rgb, 9)
        meta[name] = {
            "fov_deg": round(float(scene.hfov_deg), 2),
            "camera_height_m": round(float(scene.camera_height), 2),
            "seed": seed,
            "family": family,
            "generator": 1,
        }
    io.write_json(out / "examples.json", meta)
    print(f"wrote {len(meta)} examples to {out}")


if __name__ == "__main__":
    default = Path(__file__).resolve().parents[1] / "src" / "reflectdepth" / "examples"
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else default)
