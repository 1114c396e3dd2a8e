"""Tests for pbts_drake.posenet (plain torch): dataset format, PoseNet, training, loading, search.

The data are synthetic, written in the exact folder format of ``pbts collect``: a white disc
whose centre encodes (alpha, beta) and whose radius encodes z, a mapping a small CNN learns in a
few epochs.
"""

import csv
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from pbts_drake.posenet import COMPONENTS, PREDICTED_COMPONENTS
from pbts_drake.posenet.dataset import LABELS_HEADER, LabelScaler, image_filename, load_dataset, split
from pbts_drake.posenet.evaluate import PAPER_MAE, evaluate, format_comparison
from pbts_drake.posenet.model import CPU_DEFAULT, PAPER, PoseNet, PoseNetConfig, preset
from pbts_drake.posenet.predictor import PosePredictor
from pbts_drake.posenet.train import train

pytestmark = pytest.mark.training

SIZE = 128
RANGES = {"surface": {"x": [0, 0], "y": [0, 0], "z": [-5, -1], "alpha": [-15, 15], "beta": [-15, 15],
                      "gamma": [0, 0]},
          "edge": {"x": [-5, 5], "y": [0, 0], "z": [-5, -1], "alpha": [-15, 15], "beta": [-15, 15],
                   "gamma": [-45, 45]}}
SENSOR = {"pins": 127, "dome_radius_mm": 20.0, "processing": {"threshold_block": 11, "crop": [0, 0, 480, 480]}}
#: A config small enough to train in seconds.
TINY = PoseNetConfig(conv_layers=4, filters=8, dense_units=32, batch_size=16, learning_rate=3e-3,
                     max_epochs=8, patience=8, lr_patience=3, seed=0)


def synthetic_image(pose6) -> np.ndarray:
    x, _, z, alpha, beta, gamma = pose6
    image = np.zeros((SIZE, SIZE), np.uint8)
    centre = (int(round(64 + 2.2 * alpha + 2.0 * x)), int(round(64 + 2.2 * beta)))
    cv2.circle(image, centre, int(round(8 - 3 * z)), 255, -1)
    if gamma:  # a bar whose angle encodes yaw
        c, s = np.cos(np.radians(gamma)), np.sin(np.radians(gamma))
        cv2.line(image, (int(64 - 50 * c), int(64 - 50 * s)), (int(64 + 50 * c), int(64 + 50 * s)), 255, 3)
    return image


def write_dataset(root, n=200, feature="surface", seed=0):
    """Writes a synthetic dataset of ``n`` samples in the folder format of ``pbts collect``."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    ranges = RANGES[feature]
    poses = np.array([[rng.uniform(*ranges[c]) for c in COMPONENTS] for _ in range(n)])
    displacements = rng.uniform(-5, 5, (n, 6)) * [1, 1, 0, 1, 1, 1]
    with (root / "labels.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(LABELS_HEADER)
        for i in range(n):
            cv2.imwrite(str(root / image_filename(i)), synthetic_image(poses[i]))
            w.writerow([i, image_filename(i), *(f"{v:.6f}" for v in poses[i]), *(f"{v:.6f}" for v in displacements[i])])
    meta = {"feature": feature, "components": list(PREDICTED_COMPONENTS[feature]), "label_ranges": ranges,
            "image_size": SIZE, "sensor": SENSOR, "seed": seed, "version": "test", "n_samples": n}
    (root / "meta.json").write_text(json.dumps(meta))
    return poses


@pytest.fixture(scope="module")
def surface_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "surface"
    write_dataset(root, n=200, seed=1)
    return root


@pytest.fixture(scope="module")
def surface_data(surface_dir):
    return load_dataset(surface_dir)


@pytest.fixture(scope="module")
def trained(surface_data, tmp_path_factory):
    train_set, val_set = split(surface_data, 160, 40, seed=0)
    out = tmp_path_factory.mktemp("model")
    metrics = train(train_set, val_set, TINY, out, progress=False)
    return out, metrics, train_set, val_set


def test_load_dataset(surface_dir, surface_data):
    data = surface_data
    assert len(data) == 200
    assert data.images.dtype == torch.uint8 and tuple(data.images.shape) == (200, 1, SIZE, SIZE)
    assert set(np.unique(data.images.numpy())) <= {0, 255}
    assert data.poses.dtype == torch.float32 and tuple(data.poses.shape) == (200, 6)
    assert tuple(data.displacements.shape) == (200, 6)
    assert data.feature == "surface" and data.components == ("z", "alpha", "beta")
    assert data.sensor == SENSOR
    with (surface_dir / "labels.csv").open() as f:
        row = list(csv.DictReader(f))[7]
    assert data.poses[7, 3].item() == pytest.approx(float(row["alpha_deg"]), abs=1e-5)
    assert data.displacements[7, 0].item() == pytest.approx(float(row["dx_mm"]), abs=1e-5)
    np.testing.assert_array_equal(data.images[7, 0].numpy(), cv2.imread(str(surface_dir / row["image"]), 0))
    targets = data.targets()
    assert tuple(targets.shape) == (200, 3) and targets.abs().max() <= 1.0
    a, b = split(data, 150, 50, seed=3)
    assert len(a) == 150 and len(b) == 50
    assert not set(a.indices.tolist()) & set(b.indices.tolist())
    a2, _ = split(data, 150, 50, seed=3)
    assert torch.equal(a.indices, a2.indices)
    with pytest.raises(ValueError, match="exceeds"):
        split(data, 150, 51)


def _copy(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


def test_bad_datasets_name_the_file(surface_dir, tmp_path):
    corrupt = _copy(surface_dir, tmp_path / "corrupt")
    (corrupt / "images/000042.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really a png")
    with pytest.raises(ValueError, match="000042.png"):
        load_dataset(corrupt)

    no_labels = _copy(surface_dir, tmp_path / "no_labels")
    (no_labels / "labels.csv").unlink()
    with pytest.raises(ValueError, match="labels.csv"):
        load_dataset(no_labels)

    no_meta = _copy(surface_dir, tmp_path / "no_meta")
    (no_meta / "meta.json").unlink()
    with pytest.raises(ValueError, match="meta.json"):
        load_dataset(no_meta)

    missing_image = _copy(surface_dir, tmp_path / "missing_image")
    (missing_image / "images/000013.png").unlink()
    with pytest.raises(ValueError, match="200 samples but .*199 PNG"):
        load_dataset(missing_image)

    renamed = _copy(surface_dir, tmp_path / "renamed")
    (renamed / "images/000013.png").rename(renamed / "images/x.png")
    with pytest.raises(ValueError, match="000013.png"):
        load_dataset(renamed)

    bad_header = _copy(surface_dir, tmp_path / "bad_header")
    text = (bad_header / "labels.csv").read_text().replace("alpha_deg", "roll_deg", 1)
    (bad_header / "labels.csv").write_text(text)
    with pytest.raises(ValueError, match="header"):
        load_dataset(bad_header)

    wrong_size = _copy(surface_dir, tmp_path / "wrong_size")
    cv2.imwrite(str(wrong_size / "images/000005.png"), np.zeros((64, 64), np.uint8))
    with pytest.raises(ValueError, match="000005.png"):
        load_dataset(wrong_size)

    with pytest.raises(ValueError, match="does not exist"):
        load_dataset(tmp_path / "nowhere")


def test_label_scaler_round_trip():
    scaler = LabelScaler(PREDICTED_COMPONENTS["edge"], RANGES["edge"])
    rng = np.random.default_rng(0)
    poses = np.zeros((50, 6))
    for c in scaler.components:
        i = COMPONENTS.index(c)
        poses[:, i] = rng.uniform(*RANGES["edge"][c], 50)
    scaled = scaler.scale(poses)
    assert scaled.shape == (50, 5) and np.all(np.abs(scaled) <= 1.0)
    np.testing.assert_allclose(scaler.unscale(scaled), poses, atol=1e-4)
    lo = [RANGES["edge"][c][0] for c in COMPONENTS]
    hi = [RANGES["edge"][c][1] for c in COMPONENTS]
    np.testing.assert_allclose(scaler.scale(np.array([lo, hi])), [[-1] * 5, [1] * 5])
    with pytest.raises(ValueError, match="empty label range"):
        LabelScaler(["y"], RANGES["edge"])


@pytest.mark.parametrize("feature", ["surface", "edge"])
def test_model_shapes(feature):
    n = len(PREDICTED_COMPONENTS[feature])
    x = torch.randint(0, 2, (2, 1, SIZE, SIZE), dtype=torch.uint8) * 255
    for config in (CPU_DEFAULT[feature], PAPER[feature]):
        model = PoseNet(config, n, SIZE).eval()
        with torch.inference_mode():
            y = model(x)
        assert tuple(y.shape) == (2, n)
        assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules())
        assert model.penalty().item() >= 0
    paper = PAPER[feature]
    assert (paper.conv_layers, paper.filters, paper.kernel_size, paper.dense_units, paper.batch_size) == (5, 256, 3, 256, 16)
    assert preset("paper", feature) is paper and preset("cpu", feature) is CPU_DEFAULT[feature]
    assert CPU_DEFAULT[feature].device == "cpu"
    assert PoseNetConfig.from_dict(paper.to_dict()) == paper


def test_paper_presets_are_the_papers_table():
    s, e = PAPER["surface"], PAPER["edge"]
    assert (s.activation, s.dropout, s.l1, s.l2) == ("elu", 0.0047, 1e-4, 0.0159)
    assert (e.activation, e.dropout, e.l1, e.l2) == ("relu", 0.07, 1e-4, 0.0019)


def test_config_validation():
    with pytest.raises(ValueError, match="activation"):
        PoseNetConfig(activation="tanh")
    with pytest.raises(ValueError, match="dropout"):
        PoseNetConfig(dropout=1.5)
    with pytest.raises(ValueError, match="device"):
        PoseNetConfig(device="tpu")
    with pytest.raises(ValueError, match="unknown fields"):
        PoseNetConfig.from_dict({"filters": 8, "bogus": 1})
    with pytest.raises(ValueError, match="one per conv layer"):
        PoseNetConfig(conv_layers=5, filters=(8, 16))
    with pytest.raises(ValueError, match="precision"):
        PoseNetConfig(precision="float16")
    with pytest.raises(ValueError, match="loss"):
        PoseNetConfig(loss="huber")
    per_layer = PoseNetConfig(conv_layers=3, filters=[4, 8, 8])  # a JSON list becomes a tuple
    assert per_layer.layer_filters == (4, 8, 8)
    assert PoseNetConfig.from_dict(json.loads(json.dumps(per_layer.to_dict()))) == per_layer


@pytest.mark.parametrize("activation", ["relu", "elu"])
def test_model_is_the_papers_layer_order(activation):
    """conv -> pool -> activation (as computed) equals the paper's conv -> activation -> pool."""
    config = PoseNetConfig(conv_layers=3, filters=(4, 8, 8), dense_units=16, activation=activation)
    model = PoseNet(config, 3, 32).eval()
    act = torch.nn.ReLU() if activation == "relu" else torch.nn.ELU()
    convs = [m for m in model.features if isinstance(m, torch.nn.Conv2d)]
    x = torch.rand(5, 1, 32, 32)
    y = x
    for conv in convs:
        y = torch.nn.functional.max_pool2d(act(conv(y)), 2)
    with torch.inference_mode():
        torch.testing.assert_close(model(x), model.head(y))
    bf16 = PoseNet(config.replace(precision="bfloat16"), 3, 32).eval()
    bf16.load_state_dict(model.state_dict())
    with torch.inference_mode():
        out = bf16(x)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, model(x), atol=0.05, rtol=0.05)


def test_training_reduces_validation_loss(trained):
    out, metrics, train_set, val_set = trained
    for name in ("model.pt", "meta.json", "loss.png"):
        assert (out / name).is_file(), name
    history = metrics["history"]
    baseline = float(val_set.targets().square().mean())  # the loss of predicting the range centres
    assert metrics["best_val_loss"] < 0.3 * baseline, (metrics["best_val_loss"], baseline)
    assert metrics["best_val_loss"] < history[0]["val_loss"]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["feature"] == "surface" and meta["components"] == ["z", "alpha", "beta"]
    assert meta["image_size"] == SIZE and meta["sensor"] == SENSOR
    assert meta["label_ranges"]["alpha"] == [-15.0, 15.0]
    assert meta["config"] == TINY.to_dict()
    assert meta["epochs_run"] == len(history) and meta["best_val_loss"] == metrics["best_val_loss"]
    assert meta["train_wall_time_s"] > 0 and "version" in meta
    assert set(meta["val_mae"]) == {"z_mm", "alpha_deg", "beta_deg"}


def test_cosine_anneal_and_weight_average(surface_data, tmp_path):
    """The annealed run ends at a small learning rate; the saved weights are the moving average."""
    train_set, val_set = split(surface_data, 160, 40, seed=0)
    config = TINY.replace(cosine_anneal=True, ema_decay=0.9, lr_patience=100)
    metrics = train(train_set, val_set, config, tmp_path / "m", progress=False)
    rates = [h["lr"] for h in metrics["history"]]
    assert all(a >= b for a, b in zip(rates, rates[1:])) and rates[-1] < 0.05 * config.learning_rate
    baseline = float(val_set.targets().square().mean())
    assert metrics["best_val_loss"] < 0.3 * baseline
    predicted = PosePredictor(tmp_path / "m").predict(val_set.images.numpy()[:, 0])
    truth = val_set.poses.numpy()
    # The saved weights reproduce the best validation loss: they are the averaged ones validated.
    scaled = val_set.scaler.scale(predicted) - val_set.scaler.scale(truth)
    assert float(np.mean(scaled ** 2)) == pytest.approx(metrics["best_val_loss"], rel=1e-3)


def test_l1_loss_is_the_validation_mae(surface_data, tmp_path):
    """With loss="l1" the network is fitted and early-stopped on the mean absolute error."""
    train_set, val_set = split(surface_data, 160, 40, seed=0)
    config = TINY.replace(loss="l1")
    metrics = train(train_set, val_set, config, tmp_path / "m", progress=False)
    baseline = float(val_set.targets().abs().mean())  # the MAE of predicting the range centres
    assert metrics["best_val_loss"] < 0.6 * baseline, (metrics["best_val_loss"], baseline)
    predicted = PosePredictor(tmp_path / "m", mirror_average=False).predict(val_set.images.numpy()[:, 0])
    scaled = val_set.scaler.scale(predicted) - val_set.scaler.scale(val_set.poses.numpy())
    assert float(np.mean(np.abs(scaled))) == pytest.approx(metrics["best_val_loss"], rel=1e-3)


def test_loss_weights_weigh_each_component(surface_data, tmp_path):
    """The validation loss is the weighted mean absolute error; the weights' mean is 1."""
    train_set, val_set = split(surface_data, 160, 40, seed=0)
    config = TINY.replace(loss="l1", loss_weights={"z": 3.0})
    weights = config.component_weights(train_set.scaler.components)
    torch.testing.assert_close(weights, torch.tensor([1.8, 0.6, 0.6]))
    metrics = train(train_set, val_set, config, tmp_path / "m", progress=False)
    predicted = PosePredictor(tmp_path / "m", mirror_average=False).predict(val_set.images.numpy()[:, 0])
    scaled = np.abs(val_set.scaler.scale(predicted) - val_set.scaler.scale(val_set.poses.numpy()))
    assert float(np.mean(scaled * weights.numpy())) == pytest.approx(metrics["best_val_loss"], rel=1e-3)
    assert json.loads((tmp_path / "m" / "meta.json").read_text())["config"]["loss_weights"] == {"z": 3.0}
    with pytest.raises(ValueError, match="loss_weights"):
        PoseNetConfig(loss_weights={"zz": 1.0})
    with pytest.raises(ValueError, match="loss_weights"):
        PoseNetConfig(loss_weights={"z": 0.0})


def test_coord_channels_tell_the_network_where_it_looks(surface_data, tmp_path):
    """With coordinate channels the first layer reads (image, column, row); the frozen predictor
    gives the eager network's answers at any batch size."""
    config = TINY.replace(coord_channels=True)
    model = PoseNet(config, 3, SIZE).eval()
    first = next(m for m in model.features if isinstance(m, torch.nn.Conv2d))
    assert first.in_channels == 3
    assert "coords" not in model.state_dict()  # fixed, not a weight
    # A kernel that reads only the column channel sees the column, whatever the image.
    with torch.no_grad():
        first.weight.zero_()
        first.bias.zero_()
        first.weight[0, 1, 1, 1] = 1.0
        columns = first(model.with_coords(torch.zeros(1, 1, SIZE, SIZE)))[0, 0]
    torch.testing.assert_close(columns[0], torch.linspace(-1, 1, SIZE))
    train_set, val_set = split(surface_data, 64, 32, seed=0)
    train(train_set, val_set, config.replace(max_epochs=2), tmp_path / "m", progress=False)
    predictor = PosePredictor(tmp_path / "m", mirror_average=False)
    images = val_set.images.numpy()[:, 0]
    with torch.inference_mode():
        eager = predictor.model(torch.from_numpy(images[:, None])).numpy()
    np.testing.assert_allclose(predictor.scaler.scale(predictor.predict(images)), eager, atol=1e-5)
    np.testing.assert_allclose(predictor.predict(images[:1]), predictor.predict(images)[:1], atol=1e-4)


def test_precision_is_float32_unless_bfloat16_is_asked_for():
    """No precision is chosen from the CPU's flags: the presets train in float32, and "auto" is
    refused by name."""
    from pbts_drake.posenet.model import CPU_DEFAULT, PAPER

    assert all(c.precision == "float32" for preset in (CPU_DEFAULT, PAPER) for c in preset.values())
    with pytest.raises(ValueError, match="precision"):
        PoseNetConfig(precision="auto")


def test_bfloat16_trained_network_predicts_in_float32_by_default(surface_data, tmp_path):
    """A network trained with bfloat16 autocast predicts in float32 unless bfloat16 is asked for,
    which then matches the autocast network and gives the same numbers on every call. The
    weights are float32 either way."""
    train_set, val_set = split(surface_data, 64, 32, seed=0)
    train(train_set, val_set, TINY.replace(precision="bfloat16", max_epochs=2), tmp_path / "m", progress=False)
    assert json.loads((tmp_path / "m" / "meta.json").read_text())["config"]["precision"] == "bfloat16"
    assert all(v.dtype == torch.float32 for v in torch.load(tmp_path / "m/model.pt", weights_only=True).values())
    exact = PosePredictor(tmp_path / "m", mirror_average=False)
    assert exact.precision == "float32"
    images = val_set.images.numpy()[:, 0]
    float32 = PoseNet(exact.config.replace(precision="float32"), 3, SIZE).eval()
    float32.load_state_dict(exact.model.state_dict())
    autocast = PoseNet(exact.config.replace(precision="bfloat16"), 3, SIZE).eval()
    autocast.load_state_dict(exact.model.state_dict())
    with torch.inference_mode():
        expected = float32(torch.from_numpy(images[:, None])).numpy()
        expected_bf16 = autocast(torch.from_numpy(images[:, None])).numpy()
    np.testing.assert_allclose(exact.scaler.scale(exact.predict(images)), expected, atol=1e-5)

    bf16 = PosePredictor(tmp_path / "m", mirror_average=False, precision="bfloat16")
    got = bf16.predict(images)
    np.testing.assert_allclose(bf16.scaler.scale(got), expected_bf16, atol=1e-5)
    np.testing.assert_array_equal(bf16.predict(images), got)
    single = np.array([bf16.predict_one(image) for image in images[:5]])
    np.testing.assert_array_equal(single, np.array([bf16.predict_one(image) for image in images[:5]]))
    with pytest.raises(ValueError, match="precision"):
        PosePredictor(tmp_path / "m", precision="float16")


def test_training_is_deterministic(surface_data, tmp_path):
    train_set, val_set = split(surface_data, 64, 32, seed=0)
    config = TINY.replace(max_epochs=2)
    a = train(train_set, val_set, config, tmp_path / "a", progress=False)
    b = train(train_set, val_set, config, tmp_path / "b", progress=False)
    assert a["best_val_loss"] == b["best_val_loss"]
    sa, sb = torch.load(tmp_path / "a/model.pt", weights_only=True), torch.load(tmp_path / "b/model.pt", weights_only=True)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_predictor_reproduces_the_trained_model(trained):
    out, metrics, _, val_set = trained
    p1, p2 = PosePredictor(out), PosePredictor(out)
    images = val_set.images.numpy()[:, 0]
    y1, y2 = p1.predict(images), p2.predict(images)
    assert y1.shape == (len(val_set), 6)
    np.testing.assert_array_equal(y1, y2)
    assert np.all(y1[:, [0, 1, 5]] == 0)  # not predicted for a surface
    # The same numbers as the validation MAE that train() computed from its in-memory model.
    mae = np.abs(y1 - val_set.poses.numpy()).mean(axis=0)
    for c, v in metrics["val_mae"].items():
        assert mae[COMPONENTS.index(c.split("_")[0])] == pytest.approx(v, rel=1e-6, abs=1e-9)
    # Batch size does not change the answer beyond float rounding; one image gives one row.
    np.testing.assert_allclose(PosePredictor(out, batch_size=7).predict(images), y1, atol=1e-4)
    np.testing.assert_allclose(p1.predict(images[3]), y1[3:4], atol=1e-4)
    assert p1.predict_one(images[3]).shape == (6,)
    with pytest.raises(ValueError, match="uint8"):
        p1.predict(images.astype(np.float32))
    with pytest.raises(ValueError, match="expected"):
        p1.predict(images[:, :64])


def test_mirror_averaged_prediction_is_equivariant(trained):
    """Averaged over the mirrors, a mirrored image gets exactly the mirrored pose."""
    from pbts_drake.posenet.augment import MIRROR_X, MIRROR_Y

    out, _, _, val_set = trained
    plain, averaged = PosePredictor(out), PosePredictor(out, mirror_average=True)
    assert not plain.mirror_average and averaged.mirror_average  # TINY trains without mirrors
    images = val_set.images.numpy()[:8, 0]
    base = averaged.predict(images)
    for mirror in (MIRROR_Y, MIRROR_X):
        flipped = np.ascontiguousarray(np.flip(images, axis=mirror.image_dim - 1))
        np.testing.assert_allclose(averaged.predict(flipped), base * np.array(mirror.signs), atol=1e-4)
    group = [images, images[:, :, ::-1], images[:, ::-1, :], images[:, ::-1, ::-1]]
    signs = [np.ones(6), np.array(MIRROR_X.signs), np.array(MIRROR_Y.signs),
             np.array(MIRROR_X.signs) * np.array(MIRROR_Y.signs)]
    manual = np.mean([plain.predict(np.ascontiguousarray(g)) * s for g, s in zip(group, signs)], axis=0)
    np.testing.assert_allclose(base, manual, atol=1e-5)
    assert averaged.predict_one(images[0]) == pytest.approx(base[0], abs=1e-5)


def test_mirror_pair_averages_the_image_and_its_half_turn(trained):
    """``mirror_average="pair"``: the image and its mirror through both surface mirrors (its 180
    degree rotation), so a rotated image gets exactly the rotated pose; anything else is refused."""
    from pbts_drake.posenet.augment import MIRROR_X, MIRROR_Y

    out, _, _, val_set = trained
    plain, pair = PosePredictor(out), PosePredictor(out, mirror_average="pair")
    assert pair.mirror_average == "pair" and len(pair._group) == 2
    images = val_set.images.numpy()[:8, 0]
    half_turn = np.ascontiguousarray(images[:, ::-1, ::-1])
    signs = np.array(MIRROR_X.signs) * np.array(MIRROR_Y.signs)
    base = pair.predict(images)
    manual = 0.5 * (plain.predict(images) + plain.predict(half_turn) * signs)
    np.testing.assert_allclose(base, manual, atol=1e-5)
    np.testing.assert_allclose(pair.predict(half_turn), base * signs, atol=1e-4)
    for bad in ("all", 2, "true"):
        with pytest.raises(ValueError, match="mirror_average"):
            PosePredictor(out, mirror_average=bad)


def test_check_compatible(trained):
    predictor = PosePredictor(trained[0])
    predictor.check_compatible("surface", SIZE, SENSOR)
    predictor.check_compatible("surface", SIZE, {"pins": 127})
    with pytest.raises(ValueError, match="feature 'edge'"):
        predictor.check_compatible("edge", SIZE, {})
    with pytest.raises(ValueError, match="image size 64"):
        predictor.check_compatible("surface", 64, {})
    with pytest.raises(ValueError, match="sensor.dome_radius_mm"):
        predictor.check_compatible("surface", SIZE, {"dome_radius_mm": 21.0})
    with pytest.raises(ValueError, match="sensor.processing.threshold_block"):
        predictor.check_compatible("surface", SIZE, {"processing": {"threshold_block": 13}})


class NotWeights:
    """An arbitrary pickled object: weights_only loading must refuse it."""

    def __reduce__(self):
        return (print, ("this must never run",))


def _model_copy(trained, tmp_path, name):
    import shutil
    return shutil.copytree(trained[0], tmp_path / name)


def test_loading_refuses_bad_model_files(trained, tmp_path):
    evil = _model_copy(trained, tmp_path, "evil")
    torch.save({"weights": NotWeights()}, evil / "model.pt")
    with pytest.raises(ValueError, match="model.pt"):
        PosePredictor(evil)

    corrupt = _model_copy(trained, tmp_path, "corrupt")
    (corrupt / "model.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="model.pt"):
        PosePredictor(corrupt)

    missing = _model_copy(trained, tmp_path, "missing")
    (missing / "model.pt").unlink()
    with pytest.raises(ValueError, match="missing model weights"):
        PosePredictor(missing)

    resized = _model_copy(trained, tmp_path, "resized")
    meta = json.loads((resized / "meta.json").read_text())
    meta["image_size"] = 96
    (resized / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="do not fit"):
        PosePredictor(resized)

    with pytest.raises(ValueError, match="nowhere does not exist"):
        PosePredictor(tmp_path / "nowhere")


def test_evaluate_writes_metrics(trained, tmp_path):
    out, _, _, val_set = trained
    metrics = evaluate(PosePredictor(out), val_set, tmp_path / "eval")
    assert set(metrics["mae"]) == {"z_mm", "alpha_deg", "beta_deg"}
    saved = json.loads((tmp_path / "eval/metrics.json").read_text())
    assert saved["mae"] == metrics["mae"] and saved["n"] == len(val_set)
    assert saved["precision"] == "float32"
    assert set(saved["paper_mae"]) == set(PAPER_MAE["surface"])
    assert (tmp_path / "eval/predictions.png").is_file()
    assert "alpha_deg" in format_comparison(metrics)
    assert PAPER_MAE["edge"] == {"x_mm": 0.3, "z_mm": 0.2, "alpha_deg": 1.2, "beta_deg": 2.4, "gamma_deg": 4.1}
    with pytest.raises(ValueError, match="feature"):
        evaluate(PosePredictor(out), val_set.subset(range(4)).__class__(
            images=val_set.images[:4], poses=val_set.poses[:4], displacements=val_set.displacements[:4],
            indices=val_set.indices[:4], meta={**val_set.meta, "feature": "edge",
                                                 "components": list(PREDICTED_COMPONENTS["edge"]),
                                                 "label_ranges": RANGES["edge"]}), tmp_path / "e2")


def test_search_is_resumable(surface_data, tmp_path):
    optuna = pytest.importorskip("optuna")
    from pbts_drake.posenet.search import search

    train_set, val_set = split(surface_data, 48, 32, seed=0)
    base = TINY.replace(max_epochs=2, filters=4, dense_units=16)
    (tmp_path / "search").mkdir()  # (a search creates no folder for a storage it is given)
    storage = f"sqlite:///{tmp_path}/search/study.db"
    first = search(train_set, val_set, base, 2, storage=storage, study_name="s", out_dir=tmp_path / "out")
    assert first["n_trials_total"] == 2
    assert set(first["best_params"]) == {"activation", "dropout", "l1", "l2", "learning_rate"}
    second = search(train_set, val_set, base, 2, storage=storage, study_name="s", out_dir=tmp_path / "out")
    assert second["n_trials_total"] == 4
    study = optuna.load_study(study_name="s", storage=storage)
    assert len(study.trials) == 4
    params = [t.params for t in study.trials]
    assert params[2] != params[0] and params[3] != params[1]  # resuming does not replay suggestions
    saved = json.loads((tmp_path / "out/best_params.json").read_text())
    assert saved["n_trials_total"] == 4 and saved["best_value"] <= first["best_value"]


def test_cli_train(surface_dir, tmp_path, capsys):
    from pbts_drake.apps.learning_cli import main

    out = tmp_path / "cli_model"
    status = main(["train", "--data", str(surface_dir), "--out", str(out), "--n-train", "40", "--n-val", "20",
                   "--epochs", "1", "--quiet", "--set", "filters=4", "--set", "dense_units=8",
                   "--set", "conv_layers=3", "--test", str(surface_dir)])
    assert status == 0
    assert (out / "model.pt").is_file() and (out / "test/metrics.json").is_file()
    meta = json.loads((out / "meta.json").read_text())
    assert meta["config"]["filters"] == 4 and meta["config"]["max_epochs"] == 1
    assert "z_mm" in capsys.readouterr().out
    assert main(["train", "--data", str(tmp_path / "nowhere"), "--out", str(out), "--quiet"]) == 2


def test_cli_train_on_data_without_skin_state_drops_the_presets_skin_outputs(tmp_path, capsys):
    """The default edge preset learns the skin's shear and twist as auxiliary outputs; data
    without them (no friction limits recorded, as a real sensor's) trains without, with a note,
    and asking for them there is refused."""
    from pbts_drake.apps.learning_cli import main
    from pbts_drake.posenet.model import preset

    assert preset("cpu", "edge").skin_aux_weight > 0
    root = tmp_path / "edge"
    write_dataset(root, n=60, feature="edge", seed=4)
    assert not load_dataset(root).has_skin_targets
    small = ["--n-train", "40", "--n-val", "20", "--epochs", "1", "--quiet", "--set", "filters=4",
             "--set", "dense_units=8", "--set", "conv_layers=3"]
    assert main(["train", "--data", str(root), "--out", str(tmp_path / "m"), *small]) == 0
    assert "no skin state" in capsys.readouterr().out
    assert json.loads((tmp_path / "m" / "meta.json").read_text())["config"]["skin_aux_weight"] == 0.0
    assert main(["train", "--data", str(root), "--out", str(tmp_path / "m2"), *small,
                 "--set", "skin_aux_weight=1"]) == 2
    assert "no skin state" in capsys.readouterr().err


def test_learning_does_not_import_drake():
    code = ("import sys; import pbts_drake.apps.learning_cli, pbts_drake.posenet.train, pbts_drake.posenet.predictor, "
            "pbts_drake.posenet.evaluate, pbts_drake.posenet.search, pbts_drake.posenet.dataset; "
            "assert not [m for m in sys.modules if m.startswith('pydrake')], 'pydrake imported'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_predictor_gives_the_networks_outputs_for_binary_and_grey_images(trained):
    """The frozen inference graph computes the trained network's function on any uint8 image."""
    out, _, _, val_set = trained
    predictor = PosePredictor(out, mirror_average=False, precision="float32")
    binary = val_set.images.numpy()[:8, 0]
    grey = binary // 2  # 0 / 127: not binary
    for images in (binary, grey):
        with torch.inference_mode():
            eager = predictor.model(torch.from_numpy(images[:, None])).numpy()
        np.testing.assert_allclose(predictor.scaler.scale(predictor.predict(images)), eager, atol=1e-5)


def test_skin_targets_are_the_displacement_clipped_at_the_friction_limits():
    from pbts_drake.posenet.dataset import TactileDataset

    meta = {"feature": "edge", "components": list(PREDICTED_COMPONENTS["edge"]), "label_ranges": RANGES["edge"],
            "image_size": SIZE, "sensor": {"shear_limit_per_depth": 0.35, "torsion_limit_deg_per_depth": 1.5}}
    poses = torch.tensor([[0, 0, -2, 0, 0, 0], [0, 0, -4, 0, 0, 10]], dtype=torch.float32)
    displacements = torch.tensor([[3, 4, 0, 0, 0, 5], [0.5, -0.5, 0, 2, 2, -1]], dtype=torch.float32)
    data = TactileDataset(images=torch.zeros((2, 1, SIZE, SIZE), dtype=torch.uint8), poses=poses,
                          displacements=displacements, indices=torch.arange(2), meta=meta)
    # Depth 2 mm: shear limit 0.7 mm (the 5 mm slide slips), twist limit 3 deg; depth 4 mm: both stick.
    # Scaled by the limits at the deepest label, 5 mm: 1.75 mm and 7.5 deg.
    expected = [[0.42 / 1.75, 0.56 / 1.75, 3 / 7.5], [0.5 / 1.75, -0.5 / 1.75, -1 / 7.5]]
    torch.testing.assert_close(data.skin_targets(), torch.tensor(expected))
    # A recorded skin state (the simulated sensor's, at capture) is used as it is.
    data.skin = torch.tensor([[0.35, -0.7, 2.5], [0.0, 0.1, -6.0]])
    torch.testing.assert_close(data.skin_targets(), torch.tensor([[0.2, -0.4, 2.5 / 7.5], [0.0, 0.1 / 1.75, -0.8]]))
    data.meta = {**meta, "sensor": {"pins": 127}}
    with pytest.raises(ValueError, match="friction limits"):
        data.skin_targets()


def test_mirrors_give_the_skin_outputs_the_signs_of_x_y_and_gamma():
    from pbts_drake.posenet.augment import MirrorAugmentation

    components = PREDICTED_COMPONENTS["edge"]
    augment = MirrorAugmentation("edge", components, np.zeros(len(components)), sign_like=("x", "y", "gamma"))
    images = torch.arange(64 * SIZE * SIZE, dtype=torch.float32).reshape(64, 1, SIZE, SIZE)
    targets = torch.ones((64, len(components) + 3))
    mirrored_images, mirrored = augment(images, targets, torch.Generator().manual_seed(0))
    flipped = (mirrored_images != images).flatten(1).any(dim=1)
    assert 0 < int(flipped.sum()) < 64
    # y -> -y: x, z, beta keep their sign, alpha and gamma change it; shear x keeps, shear y and twist change.
    torch.testing.assert_close(mirrored[flipped], torch.tensor([1, 1, -1, 1, -1, 1, -1, -1.0]).expand(int(flipped.sum()), 8))
    torch.testing.assert_close(mirrored[~flipped], targets[~flipped])


def test_skin_aux_outputs_are_trained_and_dropped(tmp_path):
    root = tmp_path / "edge"
    write_dataset(root, n=120, feature="edge", seed=3)
    meta = json.loads((root / "meta.json").read_text())
    meta["sensor"] = {**SENSOR, "shear_limit_per_depth": 0.35, "torsion_limit_deg_per_depth": 1.5}
    (root / "meta.json").write_text(json.dumps(meta))
    train_set, val_set = split(load_dataset(root), 90, 30, seed=0)
    config = TINY.replace(max_epochs=3, skin_aux_weight=1.0, mirror_augmentation=True, loss="l1")
    plain = train(train_set, val_set, config.replace(skin_aux_weight=0.0), tmp_path / "plain", progress=False)
    metrics = train(train_set, val_set, config, tmp_path / "aux", progress=False)
    # The validation loss also counts the three skin outputs, so it is not the plain network's.
    assert metrics["best_val_loss"] != pytest.approx(plain["best_val_loss"], rel=1e-6)
    state = torch.load(tmp_path / "aux" / "model.pt", weights_only=True)
    assert state["head.5.weight"].shape[0] == len(PREDICTED_COMPONENTS["edge"])  # the aux outputs dropped
    assert json.loads((tmp_path / "aux" / "meta.json").read_text())["config"]["skin_aux_weight"] == 1.0
    predicted = PosePredictor(tmp_path / "aux").predict(val_set.images.numpy()[:, 0])
    assert predicted.shape == (30, 6) and np.all(np.isfinite(predicted))
    assert set(metrics["val_mae"]) == {"x_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg"}
    with pytest.raises(ValueError, match="skin_aux_weight"):
        PoseNetConfig(skin_aux_weight=-1.0)


def test_the_predictor_keeps_the_faster_first_layer_with_the_same_outputs(trained):
    """Binary images take the table where it is kept, grey ones the convolution; either way the
    network's outputs. Which one a predictor keeps is timed at load, or fixed by first_layer=."""
    out, _, _, val_set = trained
    table = PosePredictor(out, mirror_average=False, first_layer="table")
    convolution = PosePredictor(out, mirror_average=False, first_layer="convolution")
    timed = PosePredictor(out, mirror_average=False)
    assert (table.first_layer, convolution.first_layer) == ("table", "convolution")
    assert timed.first_layer in ("table", "convolution")
    binary = val_set.images.numpy()[:8, 0]
    grey = binary // 2
    assert table._inputs(binary)[1] and not table._inputs(grey)[1] and not convolution._inputs(binary)[1]
    for images in (binary, grey):
        with torch.inference_mode():
            eager = table.model(torch.from_numpy(images[:, None])).numpy()
        for predictor in (table, convolution, timed):
            np.testing.assert_allclose(predictor.scaler.scale(predictor.predict(images)), eager, atol=1e-5)
    with pytest.raises(ValueError, match="first_layer"):
        PosePredictor(out, first_layer="lookup")
