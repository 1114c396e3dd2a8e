"""PoseEstimator: a trained PoseNet in the diagram, refusing what does not fit."""

import numpy as np
import pytest
from pydrake.systems.sensors import ImageGrey8U

from pbts_drake.servo.pose_estimator import NoContactError, PoseEstimator
from pbts_drake.tactip.config import SimTactip


def _image(array):
    image = ImageGrey8U(array.shape[1], array.shape[0])
    image.mutable_data[:, :, 0] = array
    return image


def test_estimate_from_an_image(tiny_model):
    model_dir, data = tiny_model
    estimator = PoseEstimator(model_dir, "edge", SimTactip())
    context = estimator.CreateDefaultContext()
    image = data.images[0, 0].numpy()
    estimator.GetInputPort("tactile_image").FixValue(context, _image(image))
    estimator.GetInputPort("in_contact").FixValue(context, [1.0])
    estimate = estimator.GetOutputPort("pose_estimate").Eval(context)
    assert estimate.shape == (6,)
    assert estimate[1] == 0  # y is not predicted for an edge
    np.testing.assert_allclose(estimate, estimator.predictor.predict_one(image) * [1, 0, 1, 1, 1, 1])
    X = estimator.GetOutputPort("X_FS_estimated").Eval(context)
    np.testing.assert_allclose(X.translation() * 1e3, estimate[:3], atol=1e-9)


def test_an_estimate_on_two_threads_is_the_estimate_on_one(tiny_model):
    import torch

    from pbts_drake.core.threads import SetComputeThreads

    model_dir, data = tiny_model
    before = torch.get_num_threads()
    try:
        image = data.images[0, 0].numpy()
        estimator = PoseEstimator(model_dir, "edge", SimTactip())
        SetComputeThreads(torch_threads=2)
        assert torch.get_num_threads() == 2
        on_two = estimator.predictor.predict_one(image)
        SetComputeThreads(torch_threads=1)
        np.testing.assert_allclose(estimator.predictor.predict_one(image), on_two, atol=1e-5)
    finally:
        torch.set_num_threads(before)


def test_a_servo_run_sets_the_posenet_threads_of_its_scenario(tmp_path):
    import torch

    from pbts_drake.core.paths import scenarios_file
    from pbts_drake.servo.run import RunServo
    from pbts_drake.servo.scenario import LoadScenario, PoseNet

    before = torch.get_num_threads()
    try:
        scenario = LoadScenario(filename=scenarios_file(), scenario_name="sphere")
        scenario.experiment.estimator, scenario.experiment.steps = PoseNet(threads=2), 2
        RunServo(scenario, tmp_path / "run")
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_no_contact_is_a_clear_error(tiny_model):
    model_dir, data = tiny_model
    estimator = PoseEstimator(model_dir, "edge", SimTactip())
    context = estimator.CreateDefaultContext()
    estimator.GetInputPort("tactile_image").FixValue(context, _image(data.images[0, 0].numpy()))
    estimator.GetInputPort("in_contact").FixValue(context, [0.0])
    with pytest.raises(NoContactError, match="no contact"):
        estimator.GetOutputPort("X_FS_estimated").Eval(context)


def test_mismatched_feature_or_sensor_is_refused(tiny_model):
    model_dir, _ = tiny_model
    with pytest.raises(ValueError, match="feature 'surface'"):
        PoseEstimator(model_dir, "surface", SimTactip())
    with pytest.raises(ValueError, match="pin_length_mm"):
        PoseEstimator(model_dir, "edge", SimTactip(pin_length_mm=2.0))
    config = SimTactip()
    config.image_processing.size = 96
    with pytest.raises(ValueError, match="image size 96"):
        PoseEstimator(model_dir, "edge", config)


def test_corrupt_model_file_is_refused(tiny_model, tmp_path):
    model_dir, _ = tiny_model
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "meta.json").write_text((model_dir / "meta.json").read_text())
    (broken / "model.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="model.pt"):
        PoseEstimator(broken, "edge", SimTactip())
