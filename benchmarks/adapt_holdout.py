"""Adaptation settings judged on photos the adaptation did not see, without labels.

Takes the prepared photos of an ``adapt`` run over a whole folder (``RUN/prepared.safetensors``:
each photo at network size with its mask, prior and reflection stereo depth), holds out every
``--every``-th photo, adapts on the others once per variant (``key=value`` AdaptConfig
overrides; the same photos, steps and seed for each) and scores each adapted depth network on
the held-out photos' own stereo depth — the reflection's measurement, no label:

* ``stereo AbsRel``: the network's depth against the stereo depth on its matched dry cells,
  median-scaled per photo (the mean over the held-out photos with stereo);
* ``level AbsRel``: the same, but each half of the photo (left, right) takes its level from
  the other half's stereo depth (the median ratio) and is not median-scaled: whether the
  depth's level carries across the photo (the water, at the plane's depth, is scored with
  the entire image's one scale, so it needs the dry level right away from the matches too);
* ``slope``: the folder slope of the stereo depth against the network's
  (:func:`reflectdepth.depth_range.folder_slope`; 1 = the network spreads its depths as the
  reflection does);
* ``waterline AbsRel``: on the held-out photos whose plane is the reflection's, the
  network's depth at the waterline cells against the plane's own depth there
  (:func:`reflectdepth.shoreline.shoreline_depth`, at unit distance), median-scaled per photo
  (mean over photos with 20 such cells): the shape of the dry depth where the land meets
  the water, pixels the stereo rarely matches;
* ``beyond plane``: on the same photos, the share of dry cells whose depth, levelled by
  the photo's stereo depth, lies beyond the water plane along its ray
  (:func:`reflectdepth.shoreline.plane_bound`; physically none);
* ``pose normal``: the pose net's angle to the reflection's normal on the held-out photos
  that have one (the fallback where the reflection finds no plane; ``plane_weight > 0``
  trains it);
* ``steps`` and ``minutes``: the run's own (a variant may set ``max_steps``; minutes
  include preparing, and are timings only where nothing else runs).

``--post-slope`` adds a row under each model: its depth with the log depth scaled about the
dry median by the folder slope the same network has on the photos it adapted on
(:func:`reflectdepth.depth_range.with_log_slope`, what ``predict --depth-slope`` does) —
whether a range measured after adaptation, on the user's own photos, carries to others.

    .venv/bin/python benchmarks/adapt_holdout.py --reference runs/adapt \\
        --photos ../shared/foreign/pool --steps 500 \\
        --variants "prior_slope=1" "prior_slope=null" -- plane_weight=0
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import machine  # noqa: E402

from reflectdepth.depth_range import folder_slope, stereo_log_slope, with_log_slope  # noqa: E402
from reflectdepth.predictor import default_weights_path  # noqa: E402
from reflectdepth.training.adapt import PREPARED_NAME, adapt  # noqa: E402
from reflectdepth.training.adapt_data import PreparedPhotos  # noqa: E402
from reflectdepth.training.config import load_config  # noqa: E402
from reflectdepth.training.export import load_networks  # noqa: E402


def subset(prepared: PreparedPhotos, keep: list[int]) -> PreparedPhotos:
    tensors = {k: v[keep] for k, v in prepared.tensors.items()}
    return PreparedPhotos(
        tensors, [prepared.names[i] for i in keep], [], [prepared.info[i] for i in keep]
    )


def waterline_scores(
    depth: np.ndarray, stereo: np.ndarray, mask: np.ndarray, K: np.ndarray, normal: np.ndarray
) -> tuple[float | None, float | None]:
    """(waterline AbsRel or None under 20 cells, share of dry cells beyond the plane or None
    without 20 stereo cells) of one photo at network size (module docstring)."""
    from reflectdepth.shoreline import plane_bound, shoreline_depth

    water = mask > 0
    shore = shoreline_depth(water, K, normal, 1.0)
    on = (shore > 0) & (depth > 0)
    line = None
    if on.sum() >= 20:
        scale = np.median(shore[on] / depth[on])
        line = float(np.mean(np.abs(depth[on] * scale - shore[on]) / shore[on]))
    matched = (stereo > 0) & ~water
    if matched.sum() < 20:
        return line, None
    level = float(np.median(stereo[matched] / depth[matched]))
    _, moved = plane_bound(depth * level, water, K, normal, 1.0)
    return line, moved / max(int((~water).sum()), 1)


def half_level_errors(depth: np.ndarray, stereo: np.ndarray, valid: np.ndarray) -> list[float]:
    """AbsRel on each half (left, right) of ``valid`` stereo cells, the depth given the level
    (median stereo/depth ratio) of the other half; halves with under 20 cells are left out."""
    left = np.zeros_like(valid)
    left[:, : valid.shape[1] // 2] = True
    errors = []
    for fit in (left, ~left):
        a, b = valid & fit, valid & ~fit
        if a.sum() >= 20 and b.sum() >= 20:
            level = np.median(stereo[a] / depth[a])
            errors.append(float(np.mean(np.abs(depth[b] * level - stereo[b]) / stereo[b])))
    return errors


@torch.no_grad()
def pose_angles(pose_net: torch.nn.Module, held: PreparedPhotos) -> np.ndarray:
    """Degrees between the pose net's normal and the reflection's, on the held-out photos
    that have one (the pose net's input as adapt's plane term gives it)."""
    from reflectdepth import geometry

    keep = [i for i, info in enumerate(held.info) if info.get("plane_source") == "reflection"]
    angles = []
    for i in keep:
        image = held.tensors["image"][i : i + 1].float() / 255.0
        mask, K = held.tensors["mask"][i : i + 1].float(), held.tensors["K"][i : i + 1]
        normal = pose_net(image * (1.0 - mask), geometry.flip_vertical(image, K))["normal"][0]
        ref = held.tensors["normal"][i].double()
        cos = float(normal.double() @ ref / normal.double().norm() / ref.norm())
        angles.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return np.asarray(angles)


@torch.no_grad()
def score(
    weights: Path, held: PreparedPhotos, slope: float | None = None, pose_net: bool = True
) -> tuple[float, float, float | None, int, str, str]:
    """(mean stereo AbsRel, mean half-photo level AbsRel, folder slope, photos scored, the
    pose net's mean / median angle to the reflection normals, the waterline AbsRel and the
    share beyond the plane as two table cells) of the bundle's networks; the depth's log
    scaled by ``slope`` about its dry median first where one is given; ``pose_net`` false
    leaves the pose net's angles out (``"-"``)."""
    nets, _ = load_networks(weights)
    angles = pose_angles(nets["pose"].eval(), held) if pose_net else np.zeros(0)
    pose = f"{angles.mean():.2f} / {np.median(angles):.2f} ({len(angles)})" if len(angles) else "-"
    net = nets["depth"].eval()
    errors, levels, slopes, lines, beyond = [], [], [], [], []
    for i in range(len(held)):
        stereo = held.tensors["stereo"][i, 0].numpy()
        mask = held.tensors["mask"][i : i + 1].float()
        dry = mask[0, 0].numpy() < 0.5
        valid = (stereo > 0) & dry
        if valid.sum() < 20:
            continue
        image = held.tensors["image"][i : i + 1].float() / 255.0
        depth = net(image, mask).depth[0, 0].float().numpy()
        if slope is not None:
            depth = with_log_slope(depth, slope, where=dry)
        d, s = depth[valid], stereo[valid]
        d = d * np.median(s) / np.median(d)
        errors.append(float(np.mean(np.abs(d - s) / s)))
        levels += half_level_errors(depth, stereo, valid)
        slopes.append(stereo_log_slope(depth, stereo, dry)[0])
        if held.info[i].get("plane_source") == "reflection":
            line, share = waterline_scores(
                depth, stereo, mask[0, 0].numpy(), held.tensors["K"][i].numpy(),
                held.tensors["normal"][i].numpy(),
            )  # fmt: skip
            lines += [] if line is None else [line]
            beyond += [] if share is None else [share]
    edge = f"{np.mean(lines):.4f} | {100 * np.mean(beyond):.2f} %"
    return (float(np.mean(errors)), float(np.mean(levels)), folder_slope(slopes), len(errors),
            pose, edge)  # fmt: skip


def post_slope_row(weights: Path, trained_on: PreparedPhotos, held: PreparedPhotos) -> None:
    """The table row of ``weights`` with its folder slope on ``trained_on`` applied."""
    own = score(weights, trained_on, pose_net=False)[2]
    if own is None:
        print("| + its own photos' folder slope: too few photos with stereo | | | | | | | | | |")
        return
    err, level, slope, n, _, edge = score(weights, held, own, pose_net=False)
    print(f"| + its own photos' folder slope {own:.3f} | {err:.4f} | {level:.4f} | {slope:.3f} "
          f"| {edge} | {n} | | | |", flush=True)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", required=True, help="an adapt run over all the photos")
    parser.add_argument("--photos", required=True, help="the folder it adapted on")
    parser.add_argument("--every", type=int, default=5, help="hold out every N-th photo")
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--variants", nargs="+", required=True, help='e.g. "prior_slope=1"')
    parser.add_argument(
        "--post-slope",
        action="store_true",
        help="also score each model with its folder slope on its own photos",
    )
    parser.add_argument("common", nargs="*", help="overrides for every variant (after --)")
    args = parser.parse_args()
    reference = Path(args.reference)
    prepared = PreparedPhotos.load(reference / PREPARED_NAME)
    held_idx = list(range(0, len(prepared), args.every))
    train_idx = [i for i in range(len(prepared)) if i not in set(held_idx)]
    held = subset(prepared, held_idx)
    print(f"{len(train_idx)} photos adapted on, {len(held_idx)} held out, {args.steps} steps; "
          f"{machine()}")  # fmt: skip
    print("| variant | held-out stereo AbsRel | level AbsRel (halves) | folder slope "
          "| waterline AbsRel | beyond plane | photos | pose normal: mean / median deg (photos) "
          "| steps | minutes |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_config("adapt", reference / "config.yaml")
        initial = Path(cfg.init_weights) if cfg.init_weights else default_weights_path()
        err, level, slope, n, pose, edge = score(initial, held)
        print(f"| the initial model | {err:.4f} | {level:.4f} | {slope:.3f} | {edge} | {n} "
              f"| {pose} | 0 | - |")  # fmt: skip
        trained_on = subset(prepared, train_idx)
        if args.post_slope:
            post_slope_row(initial, trained_on, held)
        for variant in args.variants:
            run = Path(tmp) / f"run{args.variants.index(variant)}"
            run.mkdir()
            subset(prepared, train_idx).save(run / PREPARED_NAME)
            # the reference's prepared photos (their masks) are reused, so the segmentation's
            # self-training would change only the bundle's segmentation, which is not scored
            summary = adapt(
                args.photos, run, progress=False,
                overrides=[f"max_steps={args.steps}", "max_minutes=600", "seg_self_train_steps=0",
                           *args.common, *variant.split()],
            )  # fmt: skip
            err, level, slope, n, pose, edge = score(run / "model.safetensors", held)
            print(f"| `{variant}` | {err:.4f} | {level:.4f} | {slope:.3f} | {edge} | {n} "
                  f"| {pose} | {summary['steps']} | {summary['minutes']:.1f} |",
                  flush=True)  # fmt: skip
            if args.post_slope:
                post_slope_row(run / "model.safetensors", trained_on, held)
            shutil.rmtree(run)


if __name__ == "__main__":
    main()
