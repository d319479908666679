"""tadp average-weights: the interpolation against its formula, the typed errors, and the checkpoint it writes
(loadable, resumable, without the ends' operating thresholds)."""

from __future__ import annotations

import hashlib
import json
import shutil

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from tadp.models.training.weight_average import WeightAverageError, average_checkpoints, interpolate_state


def test_interpolation_hand_computed():
    first = {"w": torch.tensor([1.0, -2.0, 4.0]), "bn.running_var": torch.tensor([1.0]),
             "bn.num_batches_tracked": torch.tensor(7)}
    second = {"w": torch.tensor([3.0, 2.0, 0.0]), "bn.running_var": torch.tensor([5.0]),
              "bn.num_batches_tracked": torch.tensor(9)}
    out = interpolate_state(first, second, 0.25)
    assert out["w"].tolist() == [1.5, -1.0, 3.0]
    assert out["bn.running_var"].tolist() == [2.0]
    # A counter is not averaged: the later run's count goes on.
    assert out["bn.num_batches_tracked"].item() == 9 and out["bn.num_batches_tracked"].dtype == torch.int64
    for weight, end in ((0.0, first), (1.0, second)):
        ends = interpolate_state(first, second, weight)
        assert torch.equal(ends["w"], end["w"]) and torch.equal(ends["bn.running_var"], end["bn.running_var"])
    half = interpolate_state({"h": torch.tensor([1.0, 3.0], dtype=torch.float16)},
                             {"h": torch.tensor([2.0, 4.0], dtype=torch.float16)}, 0.5)["h"]
    assert half.dtype == torch.float16 and half.tolist() == [1.5, 3.5]


@pytest.mark.parametrize("first, second, weight, message", [
    ({"a": torch.zeros(2)}, {"b": torch.zeros(2)}, 0.5, "different tensors"),
    ({"a": torch.zeros(2)}, {"a": torch.zeros(3)}, 0.5, "(2,)"),
    ({"a": torch.zeros(2)}, {"a": torch.zeros(2, dtype=torch.float64)}, 0.5, "float64"),
    ({"a": torch.zeros(2)}, {"a": torch.zeros(2)}, 1.5, "[0, 1]"),
    ({"a": torch.zeros(2)}, {"a": torch.zeros(2)}, -0.1, "[0, 1]"),
])
def test_interpolation_refuses_what_does_not_match(first, second, weight, message):
    with pytest.raises(WeightAverageError, match=message.replace("(", r"\(").replace(")", r"\)")
                       .replace("[", r"\[").replace("]", r"\]")):
        interpolate_state(first, second, weight)


@pytest.fixture(scope="module")
def fine_tuned_pair(tmp_path_factory):
    """A one-step run (the model fine-tuned from) and the same run resumed to two steps (the fine-tuned one)."""
    from tadp.models.training.synth import write_dataset
    from tadp.models.training.train import TrainConfig, train

    root = tmp_path_factory.mktemp("average")
    write_dataset(root / "data", 2, seed=5, progress=False)
    config = dict(epochs=4, batch_size=1, threads=1, precision="f32", gt_sampling_target=0)
    first = train("tiny", root / "data", root / "first", TrainConfig(max_steps=1, **config), progress=False,
                  log=lambda *_: None)
    shutil.copytree(root / "first", root / "second")
    second = train("tiny", root / "data", root / "second", TrainConfig(max_steps=2, **config), resume=True,
                   progress=False, log=lambda *_: None)
    return root, first, second, config


def test_averaged_checkpoint_loads_resumes_and_drops_the_thresholds(fine_tuned_pair, capsys):
    from tadp.cli import main
    from tadp.export.threshold import record_in_checkpoint
    from tadp.models import build_model
    from tadp.models.training.train import TrainConfig, train

    root, first, second, config = fine_tuned_pair
    record_in_checkpoint(first, {"value": 0.3, "chosen_on": "elsewhere"})
    out = root / "average" / "last.safetensors"
    assert main(["average-weights", "--first", str(first), "--second", str(second), "--weight", "0.75",
                 "--out", str(out)]) == 0
    assert "choose-threshold-on" in capsys.readouterr().out
    a, b, mixed = load_file(str(first)), load_file(str(second)), load_file(str(out))
    assert mixed.keys() == a.keys()
    moved = 0
    for key, value in mixed.items():
        if value.is_floating_point():
            torch.testing.assert_close(value, (0.25 * a[key].double() + 0.75 * b[key].double()).float(),
                                       rtol=0, atol=1e-6, msg=key)
            moved += int(not torch.equal(a[key], b[key]))
    assert moved > 0, "the two ends differ, so the average is a third point"
    with safe_open(str(out), "pt") as f:
        metadata = f.metadata()
    assert metadata["preset"] == "tiny" and "tadp.operating_threshold" not in metadata
    record = json.loads(out.with_suffix(".json").read_text())
    digest = {end: hashlib.sha256(end.read_bytes()).hexdigest() for end in (first, second)}
    assert record["step"] == 2 and record["weight_average"] == {
        "first": str(first), "second": str(second), "weight_of_second": 0.75, "first_step": 1, "second_step": 2,
        "first_sha256": digest[first], "second_sha256": digest[second]}
    assert out.with_suffix(".optim.safetensors").read_bytes() == second.with_suffix(".optim.safetensors").read_bytes()
    build_model("tiny", out)  # strict load
    logs = []
    resumed = train("tiny", root / "data", out.parent, TrainConfig(max_steps=3, **config), resume=True,
                    progress=False, log=logs.append)
    assert any("resumed" in line for line in logs)
    assert json.loads(resumed.with_suffix(".json").read_text())["step"] == 3


def test_average_of_two_presets_is_refused(fine_tuned_pair, tmp_path):
    from tadp.cli import main
    from tadp.models import build_model
    from tadp.models.training.train import save_checkpoint

    _, first, _, _ = fine_tuned_pair
    other = tmp_path / "other.safetensors"
    save_checkpoint(other, build_model("tadp_lite_kitti_car"), None, {"step": 0})
    with pytest.raises(WeightAverageError, match="preset 'tiny'"):
        average_checkpoints(first, other, 0.5, tmp_path / "out.safetensors")
    with pytest.raises(WeightAverageError, match="one of the checkpoints averaged"):
        average_checkpoints(first, first.parent / ".." / first.parent.name / first.name, 0.5, first)
    with pytest.raises(SystemExit, match="tadp average-weights: .*missing.safetensors"):
        main(["average-weights", "--first", str(tmp_path / "missing.safetensors"), "--second", str(first),
              "--weight", "0.5", "--out", str(tmp_path / "out.safetensors")])
    assert not (tmp_path / "out.safetensors").exists()
