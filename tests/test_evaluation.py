"""Evaluation harness: the DESIGN §8 rows, keys and values, oracle rows, perfect predictor."""

import csv
import dataclasses
import hashlib
import json
import math

import numpy as np
import pytest
from helpers import H, write_dataset

from reflectdepth import io
from reflectdepth.cli import main
from reflectdepth.errors import UserError
from reflectdepth.evaluation import (
    PER_IMAGE_COLUMNS,
    PER_IMAGE_ROWS,
    ConstantDepthPredictor,
    dry_depth_prior,
    evaluate,
    format_tables,
)
from reflectdepth.metrics import DEPTH_METRIC_KEYS, SEGMENTATION_METRIC_KEYS
from reflectdepth.pipeline import Prediction, Predictor

TOP_KEYS = {"entire", "non_reflective", "water", "segmentation", "meta"}


def key(image):
    return hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest()


class PerfectPredictor:
    """Returns the GT depth and mask of each image (looked up by its pixels)."""

    def __init__(self, root):
        self.gt = {}
        for path in sorted((root / "rgb").iterdir()):
            name = path.stem
            self.gt[key(io.read_image(path))] = (
                io.read_depth(root / "depth" / f"{name}.npy"),
                io.read_mask(root / "mask" / f"{name}.png"),
            )
        self.calls = []

    def describe(self):
        return {"perfect": True}

    def predict(self, image, K=None, mask=None, camera_height=None, plane_normal=None, **_):
        depth, gt_mask = self.gt[key(image)]
        self.calls.append({"mask": mask, "camera_height": camera_height, "normal": plane_normal})
        h, w = depth.shape
        return Prediction(
            depth=depth.copy(), mask=gt_mask, water_prob=gt_mask.astype(np.float32),
            network_depth=depth.copy(), normal=np.array([0.0, 1.0, 0.0]),
            distance=camera_height or 1.0, K=np.asarray(K), scale=1.0,
            unit="m" if camera_height else "relative", unit_description="gt",
            camera_height=camera_height, mask_source="user" if mask is not None else "predicted",
            network_size=(w, h),
        )  # fmt: skip


class FillingPredictor(PerfectPredictor):
    """The GT mask, but the segmentation's probability misses the water's left half (0.3),
    which ``mask_fill`` put back into the mask (``filled``) or not."""

    def __init__(self, root, filled):
        super().__init__(root)
        self.filled = filled

    def predict(self, image, **kwargs):
        pred = super().predict(image, **kwargs)
        prob = pred.mask.astype(np.float32)
        missed = pred.mask.copy()
        missed[:, missed.shape[1] // 2 :] = False
        prob[missed] = 0.3
        mask = pred.mask if self.filled else prob >= 0.5
        return dataclasses.replace(
            pred, water_prob=prob, mask=mask, mask_filled=int(missed.sum()) if self.filled else 0
        )


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_dataset(root)
    return root


@pytest.fixture(scope="module")
def predictor(tiny_model):
    return Predictor.from_weights(tiny_model)


def check_depth_row(row):
    assert set(row) == set(DEPTH_METRIC_KEYS)
    for k in ("a1", "a2", "a3"):
        assert 0.0 <= row[k] <= 1.0
    for k in ("abs_rel", "sq_rel", "rmse", "rmse_log"):
        assert row[k] >= 0.0 and math.isfinite(row[k])


def test_the_segmentation_scores_are_the_mask_the_depth_was_completed_with(dataset):
    """Water that ``mask_fill`` added to the mask counts as found; without it the same
    probability misses it."""
    filled = evaluate(FillingPredictor(dataset, True), dataset)["segmentation"]
    plain = evaluate(FillingPredictor(dataset, False), dataset)["segmentation"]
    assert filled["recall"] == 1.0 and filled["precision"] == 1.0
    assert plain["recall"] < 0.9 and plain["precision"] == 1.0


def test_perfect_predictor_scores_zero_error(dataset):
    result = evaluate(PerfectPredictor(dataset), dataset, gt_mask=True, gt_plane=True)
    for row in (
        result["entire"],
        result["non_reflective"],
        result["water"],
        result["metric_scale"],
    ):
        assert row["abs_rel"] < 1e-6 and row["rmse"] < 1e-4 and row["a1"] == 1.0
    for region in ("entire", "non_reflective", "water"):
        assert result["oracle_gt_mask"][region]["abs_rel"] < 1e-6
        assert result["oracle_gt_plane"][region]["abs_rel"] < 1e-6
    seg = result["segmentation"]
    assert seg["precision"] == 1.0 and seg["recall"] == 1.0 and seg["fpr"] == 0.0
    assert seg["avg_precision"] == pytest.approx(1.0)
    assert result["meta"]["counts"]["images"] == 3


def test_harness_detects_errors(dataset):
    perfect = PerfectPredictor(dataset)
    original = perfect.predict

    def noisy(image, **kwargs):
        pred = original(image, **kwargs)
        pred.depth = pred.depth * np.float32(1.1)  # 10 % too far: median scaling removes it
        pred.depth[: H // 4] *= np.float32(2.0)  # the top quarter twice too far: it does not
        return pred

    perfect.predict = noisy
    result = evaluate(perfect, dataset)
    assert result["metric_scale"]["abs_rel"] > 0.1
    assert 0.05 < result["entire"]["abs_rel"] < 1.0
    assert result["water"]["abs_rel"] < result["non_reflective"]["abs_rel"]


def test_model_evaluation_rows_keys_and_ranges(dataset, predictor):
    result = evaluate(predictor, dataset, gt_mask=True)
    assert set(result) == TOP_KEYS | {"metric_scale", "oracle_gt_mask"}
    for name in ("entire", "non_reflective", "water", "metric_scale"):
        check_depth_row(result[name])
    for region in ("entire", "non_reflective", "water"):
        check_depth_row(result["oracle_gt_mask"][region])
    assert set(result["segmentation"]) == set(SEGMENTATION_METRIC_KEYS)
    for value in result["segmentation"].values():
        assert value is None or math.isnan(value) or 0.0 <= value <= 1.0
    assert result["meta"]["counts"]["metric_scale"] == 3
    assert result["meta"]["model"]["weights"]
    text = format_tables(result)
    assert "AbsRel" in text and "oracle GT mask" in text and "metric scale" in text


def test_gt_mask_rows_use_the_gt_masks(dataset):
    perfect = PerfectPredictor(dataset)
    evaluate(perfect, dataset, gt_mask=True, limit=2)
    given = [c["mask"] for c in perfect.calls if c["mask"] is not None]
    assert len(given) == 2
    for mask, name in zip(given, ("s00", "s01"), strict=True):
        np.testing.assert_array_equal(mask, io.read_mask(dataset / "mask" / f"{name}.png"))
    # the main rows never see GT masks, and get the camera height from cameras.json
    main_calls = [c for c in perfect.calls if c["mask"] is None]
    assert [c["camera_height"] for c in main_calls] == [1.5, 2.5]


def test_refinement_is_passed_to_every_prediction(dataset):
    perfect = PerfectPredictor(dataset)
    seen = []
    original = perfect.predict

    def spy(image, **kwargs):
        seen.append(kwargs.get("refine_steps"))
        return original(image, **kwargs)

    perfect.predict = spy
    result = evaluate(perfect, dataset, gt_mask=True, refine_steps=4, limit=1)
    assert seen == [4, 4] and result["meta"]["refine_steps"] == 4


def test_metric_row_only_with_camera_heights(tmp_path):
    write_dataset(tmp_path, num=2, heights=False)
    result = evaluate(ConstantDepthPredictor(), tmp_path)
    assert set(result) == TOP_KEYS
    # constant depth after median scaling: exact on a constant wall, wrong on the water
    assert result["non_reflective"]["abs_rel"] < 1e-6
    assert result["entire"]["abs_rel"] > 0.1
    with pytest.raises(UserError, match="limit"):
        evaluate(ConstantDepthPredictor(), tmp_path, limit=0)


def test_cli_evaluate_writes_json_with_exact_keys(dataset, tmp_path, capsys):
    out = tmp_path / "res" / "metrics.json"
    code = main(
        ["evaluate", "--data", str(dataset), "--baseline", "constant", "--json", str(out),
         "--no-progress"]
    )  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    assert "entire image" in printed and "δ<1.25" in printed
    result = json.loads(out.read_text())
    assert set(result) == TOP_KEYS | {"metric_scale"}
    check_depth_row(result["entire"])
    assert result["meta"]["baseline"] == "constant"
    assert result["meta"]["command"].startswith("reflectdepth")


def test_cli_evaluate_bad_data_is_one_line(tmp_path, capsys):
    code = main(["evaluate", "--data", str(tmp_path / "nope"), "--baseline", "constant"])
    err = capsys.readouterr().err
    assert code != 0 and len(err.strip().splitlines()) == 1 and "nope" in err


def test_constant_plane_baseline_completes_the_water_with_the_level_plane(dataset):
    """The fixture's water is the level plane one camera height down: with the GT mask the
    prior's water is exact (scaled at the scene's scale), the dry wall a constant."""
    result = evaluate(ConstantDepthPredictor(4.0, plane="level"), dataset, gt_mask=True)
    plain = evaluate(ConstantDepthPredictor(), dataset, gt_mask=True)
    oracle = result["oracle_gt_mask"]
    assert oracle["non_reflective"]["abs_rel"] < 1e-6  # a constant on a constant wall
    assert oracle["entire"]["abs_rel"] < plain["oracle_gt_mask"]["entire"]["abs_rel"] - 0.1
    # without a mask it is the plain constant
    assert result["entire"] == pytest.approx(plain["entire"])
    # the wall is 8 + 4i m, the height 1.5 + i m: 5.33, 4.8, 4.57 heights -> median 4.8
    at_prior = evaluate(ConstantDepthPredictor(4.8, plane="level"), dataset, gt_mask=True)
    assert at_prior["oracle_gt_mask"]["entire"]["abs_rel"] < oracle["entire"]["abs_rel"]
    assert result["meta"]["model"] == {"baseline": "constant+level-plane", "depth": 4.0}
    with pytest.raises(UserError, match="must be > 0"):
        ConstantDepthPredictor(0.0)


def test_dry_depth_prior_and_cli_constant_plane(dataset, tmp_path, capsys):
    assert dry_depth_prior(dataset, split="test") == pytest.approx(4.8, rel=1e-3)
    out = tmp_path / "cp.json"
    code = main(
        ["evaluate", "--data", str(dataset), "--baseline", "constant-plane", "--gt-mask",
         "--baseline-depth", "5.6", "--json", str(out), "--no-progress"]
    )  # fmt: skip
    assert code == 0
    assert json.loads(out.read_text())["meta"]["model"]["depth"] == 5.6
    code = main(
        ["evaluate", "--data", str(dataset), "--baseline", "constant-plane", "--gt-mask",
         "--baseline-depth", "5.6", "--plane", "reflection", "--json", str(out), "--no-progress"]
    )  # fmt: skip
    assert code == 0
    assert json.loads(out.read_text())["meta"]["model"]["baseline"] == "constant+reflection-plane"
    # the default prior reads the training split, which is empty here: a clear error
    code = main(["evaluate", "--data", str(dataset), "--baseline", "constant-plane"])
    assert code != 0 and "no usable samples" in capsys.readouterr().err
    code = main(["evaluate", "--data", str(dataset), "--baseline-depth", "3"])
    assert code != 0 and "--baseline-depth is for" in capsys.readouterr().err


# ------------------------------------------------------------------------------ per image


def test_per_image_records_are_the_values_the_rows_average(tmp_path):
    names = write_dataset(tmp_path)
    io.write_mask_png(tmp_path / "mask" / "s00.png", np.zeros((H, 96), bool))  # no water
    predictor = ConstantDepthPredictor(4.0, plane="reflection")
    result = evaluate(predictor, tmp_path, gt_mask=True, gt_plane=True, per_image=True)
    records = result["per_image"]
    assert [(r["name"], r["row"]) for r in records] == [
        (name, row) for name in names for row in PER_IMAGE_ROWS
    ]
    assert all(list(r) == list(PER_IMAGE_COLUMNS) for r in records)
    by_row = {row: [r for r in records if r["row"] == row] for row in PER_IMAGE_ROWS}
    for region in ("entire", "non_reflective", "water"):
        for key in DEPTH_METRIC_KEYS:
            column = f"{region}_{key}"
            assert np.nanmean([r[column] for r in by_row["predicted"]]) == pytest.approx(
                result[region][key], abs=1e-12
            )
            for row in ("oracle_gt_mask", "oracle_gt_plane"):
                mean = np.nanmean([r[column] for r in by_row[row]])
                assert mean == pytest.approx(result[row][region][key], abs=1e-12)
            assert all(math.isnan(r[column]) for r in by_row["metric_scale"]) == (
                region != "entire"
            )
    metric = np.mean([r["entire_abs_rel"] for r in by_row["metric_scale"]])
    assert metric == pytest.approx(result["metric_scale"]["abs_rel"], abs=1e-12)
    # s00 has no water: its water cells are NaN, recall undefined, precision 0 (all called water)
    s00 = by_row["predicted"][0]
    assert math.isnan(s00["water_abs_rel"]) and math.isnan(s00["seg_recall"])
    assert s00["seg_precision"] == 0.0 and s00["seg_fpr"] == 1.0
    # segmentation scores only where the model predicted the mask
    assert all(math.isnan(r["seg_precision"]) for r in by_row["oracle_gt_mask"])
    assert all(0.0 <= r["seg_precision"] <= 1.0 for r in by_row["predicted"][1:])
    # without a mask the constant's plane is the level one, the fixture's GT plane
    errors = [r["plane_normal_error_deg"] for r in by_row["predicted"]]
    assert errors == pytest.approx([0.0, 0.0, 0.0], abs=1e-6)
    assert "per_image" not in evaluate(predictor, tmp_path, limit=1)


def test_cli_evaluate_per_image_csv_matches_the_json(dataset, tiny_model, tmp_path, capsys):
    out_csv, out_json = tmp_path / "res" / "per_image.csv", tmp_path / "res" / "metrics.json"
    code = main(
        ["evaluate", "--data", str(dataset), "--weights", str(tiny_model), "--gt-mask",
         "--gt-plane", "--per-image", str(out_csv), "--json", str(out_json), "--no-progress"]
    )  # fmt: skip
    assert code == 0 and f"wrote {out_csv}" in capsys.readouterr().out
    result = json.loads(out_json.read_text())
    assert "per_image" not in result
    with open(out_csv, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
    assert reader.fieldnames == list(PER_IMAGE_COLUMNS) and reader.fieldnames[0] == "name"
    for column in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1"):
        for region in ("entire", "non_reflective", "water"):
            assert f"{region}_{column}" in reader.fieldnames
    assert {"seg_precision", "seg_recall", "plane_normal_error_deg"} <= set(reader.fieldnames)
    # three images with heights and planes: one line per image per row kind
    assert sorted((r["name"], r["row"]) for r in rows) == sorted(
        (name, row) for name in ("s00", "s01", "s02") for row in PER_IMAGE_ROWS
    )
    predicted = [r for r in rows if r["row"] == "predicted"]
    mean = np.mean([float(r["entire_abs_rel"]) for r in predicted])
    assert mean == pytest.approx(result["entire"]["abs_rel"], abs=1e-6)
    assert all(0.0 <= float(r["seg_precision"]) <= 1.0 for r in predicted)
    assert all(0.0 <= float(r["plane_normal_error_deg"]) <= 90.0 for r in predicted)
    # the GT normal given to the model is not its prediction: no plane error there
    assert all(r["plane_normal_error_deg"] == "" for r in rows if r["row"] == "oracle_gt_plane")
    assert all(r["water_abs_rel"] == "" for r in rows if r["row"] == "metric_scale")
    assert not list(out_csv.parent.glob(".*"))  # no temporary file left behind
    code = main(["evaluate", "--data", str(dataset), "--baseline", "constant", "--per-image",
                 str(tmp_path)])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1 and len(err.strip().splitlines()) == 1 and "is a folder" in err
