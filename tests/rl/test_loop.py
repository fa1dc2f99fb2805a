"""The shared training machinery: NaN guard, atomic resume state, log truncation."""

import json

import pytest
import torch

from recoverfly.rl.loop import TrainingDiverged, TrainLoop


def make_loop(tmp_path, lr=0.1):
    torch.manual_seed(0)
    module = torch.nn.Linear(3, 1)
    loop = TrainLoop(module, tmp_path, {"policy": [module.weight], "value": [module.bias]},
                     {"policy": lr, "value": lr}, 0.0, 1.0, 0, 10, 0.1)
    return module, loop


def test_nan_loss_stops_before_the_update(tmp_path):
    module, loop = make_loop(tmp_path)
    before = module.weight.detach().clone()
    with pytest.raises(TrainingDiverged, match="last checkpoint kept"):
        loop.step(module(torch.ones(1, 3)).sum() * float("nan"))
    assert torch.equal(module.weight, before)


def test_non_finite_gradient_stops_before_the_update(tmp_path):
    module, loop = make_loop(tmp_path)
    before = module.weight.detach().clone()
    loss = torch.sqrt(module.weight.sum() * 0.0)  # finite loss (0), gradient 0 * inf = NaN
    assert torch.isfinite(loss)
    with pytest.raises(TrainingDiverged):
        loop.step(loss)
    assert torch.equal(module.weight, before)


def test_state_round_trip_restores_weights_optimiser_and_log(tmp_path):
    module, loop = make_loop(tmp_path)
    loop.step(module(torch.ones(2, 3)).pow(2).sum())
    loop.schedule_step()
    loop.log({"update": 1})
    loop.save_state({"epoch": 1})
    saved = module.weight.detach().clone()
    loop.step(module(torch.ones(2, 3)).pow(2).sum())
    loop.log({"update": 2})
    extra = loop.load_state()
    assert extra == {"epoch": 1} and torch.equal(module.weight, saved)
    lines = (tmp_path / "log.jsonl").read_text().splitlines()
    assert [json.loads(line) for line in lines] == [{"update": 1}]
    assert loop.scheduler.last_epoch == 1


def test_tensorboard_without_the_package_is_one_clear_error(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_tensorboard(name, *args, **kwargs):
        if name.startswith("torch.utils.tensorboard"):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_tensorboard)
    module = torch.nn.Linear(3, 1)
    with pytest.raises(Exception, match="pip install tensorboard"):
        TrainLoop(module, tmp_path, {"policy": [module.weight], "value": []}, {"policy": 0.1}, 0.0, 1.0, 0, 10, 0.1,
                  tensorboard=True)
