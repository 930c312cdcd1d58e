"""Training: a tiny model overfits 16 masks; a run survives a kill and resumes; NaN and bad configs stop cleanly."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from tooltipnet.errors import InputError, TooltipnetError
from tooltipnet.eval.metrics import frame_rmse
from tooltipnet.training.config import load_config
from tooltipnet.training.data import TipDataset, load_samples
from tooltipnet.training.module import TipNetModule
from tooltipnet.training.synthetic import write_synthetic_dataset

ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "configs" / "tiny.yaml")


def _module(cfg):
    m = TipNetModule(cfg.to_dict())
    m.log = m.log_dict = lambda *a, **k: None  # no trainer attached: logging is a no-op here
    return m


def test_tiny_model_overfits_16_masks_below_2px(tmp_path):
    torch.manual_seed(0)
    folder = write_synthetic_dataset(tmp_path / "d", 16, seed=2, size=(128, 128), test_fraction=0.0)
    cfg = load_config(TINY)
    ds = TipDataset(load_samples(folder), cfg.model.frame_size, cfg.data, augment=False)
    batch = torch.utils.data.default_collate([ds[i] for i in range(16)])
    module = _module(cfg)
    opt = torch.optim.Adam(module.parameters(), 3e-3)
    rmse = np.inf
    for step in range(1, 201):  # reaches < 2 px near step 75 on 2 cores (a few seconds)
        module.train()
        loss = module.training_step(batch, 0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 25 == 0:
            module.eval()
            with torch.no_grad():
                out = module.net(module._parts(batch["labels"]))  # inference path: crops at the coarse tips
            rmse = float(frame_rmse(out["tips"].numpy(), batch["tips"].numpy()).mean())
            if rmse < 2.0:
                break
    assert rmse < 2.0, f"RMSE {rmse:.2f} px after {step} steps"


def test_nan_loss_stops_with_a_clear_message():
    cfg = load_config(TINY)
    module = _module(cfg)
    batch = {"labels": torch.zeros(2, 128, 128, dtype=torch.uint8),
             "tips": torch.full((2, 2, 2), float("nan")), "valid": torch.ones(2, 2, dtype=torch.bool)}
    batch["labels"][:, 60:70, 60:70] = 3
    with pytest.raises(TooltipnetError, match="loss became nan"):
        module.training_step(batch, 0)


def test_config_errors_name_the_key(tmp_path):
    with pytest.raises(InputError, match="unknown config key 'train.lrr'"):
        load_config(TINY, ["train.lrr=1"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  backbon: resnet18\n")
    with pytest.raises(InputError, match="model.backbon"):
        load_config(bad)
    with pytest.raises(InputError, match="must be a int"):
        load_config(TINY, ["train.epochs=many"])
    with pytest.raises(InputError, match="train.tip_order 'jaw': choose one of axis, axis_along, best"):
        load_config(TINY, ["train.tip_order=jaw"])
    cfg = load_config(TINY, ["train.lr=1e-4", "model.refine=false", "seed=3"])
    assert cfg.train.lr == 1e-4 and cfg.model.refine is False and cfg.seed == 3


def test_precision_auto_follows_the_cpu_and_a_slow_bf16_is_named(monkeypatch, caplog):
    """auto trains in bf16 only where the CPU has bf16 units; an unknown precision is a config error; bf16 asked for
    on a CPU without them is kept but warned about (it ran 15x slower than float32 on an AVX2 CPU)."""
    from tooltipnet import hardware
    from tooltipnet.training.run import training_precision

    flags = Path("/proc/cpuinfo").read_text().split() if Path("/proc/cpuinfo").is_file() else None
    if flags is not None:  # the probe agrees with what the kernel says the CPU has
        assert hardware.cpu_has_fast_bf16() == bool({"amx_tile", "avx512_bf16"} & set(flags))
    assert load_config(TINY, ["train.precision=auto"]).train.precision == "auto"
    with pytest.raises(InputError, match="train.precision 'half': choose one of auto, 32"):
        load_config(TINY, ["train.precision=half"])
    for fast, expected in ((True, "bf16-mixed"), (False, "32")):
        monkeypatch.setattr(hardware, "cpu_has_fast_bf16", lambda fast=fast: fast)
        assert training_precision("auto", "cpu") == expected
        caplog.clear()
        assert training_precision("bf16-mixed", "cpu") == "bf16-mixed"
        warned = [r for r in caplog.records if "no bf16 units" in r.getMessage()]
        assert len(warned) == (0 if fast else 1)
        assert training_precision("32", "cpu") == "32"


@pytest.mark.skipif(not Path("/proc/stat").is_file(), reason="reads Linux's /proc")
def test_cpu_share_tells_a_tree_s_own_work_from_the_others(caplog, spin_core):
    """A child that spins one core is its parent tree's own work and another tree's 'others'; the training
    callback names the cores that others take, and a machine with room for both says nothing."""
    import types

    from tooltipnet import hardware
    from tooltipnet.training.run import _contention_callback

    bystander = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        mine, theirs = hardware.CpuShare(), hardware.CpuShare(root=bystander.pid)
        callback = _contention_callback()(threads=2, every_s=0.5)
        trainer = types.SimpleNamespace(is_global_zero=True, global_step=7)
        callback.on_train_start(trainer, types.SimpleNamespace(device=torch.device("cpu")))
        callback.watch.share = hardware.CpuShare(root=bystander.pid)  # as if the spinner ran beside the run
        spinner = spin_core(1.5)
        spinner.wait()
        own, others = mine.sample()
        own_theirs, others_theirs = theirs.sample()
        with caplog.at_level("WARNING", logger="tooltipnet.train"):
            callback.on_train_batch_end(trainer, None, None, None, 0)
    finally:
        bystander.kill()
        bystander.wait()
    assert own >= 0.6, own  # the spinner, reaped by this process, is this tree's
    assert others_theirs >= 0.6 and own_theirs < 0.2, (own_theirs, others_theirs)
    cores = hardware.machine_cores()
    warned = [r.getMessage() for r in caplog.records if "other processes are using" in r.getMessage()]
    seen = callback.watch.other_cores  # the callback's own look, over the same seconds as ``theirs``
    assert seen >= 0.6 and len(warned) == (1 if 2 + seen > cores + 0.5 else 0), (warned, seen, cores)
    message = hardware.contention_warning("training", 2, 1.0, cores=2)
    assert message.startswith("training: other processes are using 1.0 of this machine's 2 cores")
    assert "\n" not in message
    assert hardware.contention_warning("training", 2, 0.3, cores=2) is None  # a little noise beside the run
    assert hardware.contention_warning("training", 2, 1.0, cores=16) is None  # room for both


def _cli(*args, **kw):
    return subprocess.Popen([sys.executable, "-c", "from tooltipnet.cli import main; main()", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, **kw)


def test_unknown_key_on_the_command_line_is_one_line(tmp_path):
    folder = write_synthetic_dataset(tmp_path / "d", 4, size=(128, 128))
    p = _cli("train", "--config", TINY, "--data", str(folder), "--out", str(tmp_path / "r"), "--set", "train.nope=1")
    out, _ = p.communicate(timeout=120)
    assert p.returncode == 2
    assert out.strip().splitlines()[-1].startswith("error: ") and "train.nope" in out
    assert "Traceback" not in out


def test_train_kill_and_resume(tmp_path):
    folder = write_synthetic_dataset(tmp_path / "d", 40, size=(128, 128))
    run = tmp_path / "run"
    args = ["train", "--config", TINY, "--data", str(folder), "--out", str(run), "--no-progress",
            "--set", "train.epochs=4"]
    p = _cli(*args, start_new_session=True)
    last = run / "checkpoints" / "last.ckpt"
    deadline = time.time() + 240
    while time.time() < deadline and p.poll() is None:
        if last.is_file():
            ckpt = torch.load(last, map_location="cpu", weights_only=True)
            if ckpt["epoch"] >= 1:
                break
        time.sleep(0.2)
    assert p.poll() is None, "the run ended before it could be killed: " + p.communicate()[0][-500:]
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    killed_at = torch.load(last, map_location="cpu", weights_only=True)
    assert 1 <= killed_at["epoch"] < 4
    # A second start without --resume refuses to overwrite the run.
    q = _cli(*args)
    out, _ = q.communicate(timeout=120)
    assert q.returncode == 2 and "--resume" in out
    r = _cli(*args, "--resume")
    out, _ = r.communicate(timeout=300)
    assert r.returncode == 0, out[-800:]
    assert "weights_only" not in out  # Lightning logged it at every save of last.ckpt (18 times in a 75-minute run)
    assert "litlogger" not in out  # nor its tip, at every start, to install a cloud logger
    assert "LeafSpec" not in out  # nor torch's FutureWarning about Lightning's own pytree helper
    assert "100% of the batches" not in out  # nor that a whole validation set is used, as it always is here
    final = torch.load(last, map_location="cpu", weights_only=True)
    assert final["epoch"] == 3  # the 4th epoch (0-based) finished: the run went on from where it was killed
    per_epoch = killed_at["global_step"] / (killed_at["epoch"] + 1)  # last.ckpt was written at an epoch's end
    assert per_epoch == 3  # 32 masks of the train split less 7 for validation, batch 8, last partial batch dropped
    assert final["global_step"] == 4 * per_epoch  # no step repeated or lost across the kill
    assert final["train_seconds"] >= killed_at["train_seconds"]
    assert list((run / "checkpoints").glob("best-*.ckpt"))
    metrics = (run / "logs" / "csv" / "version_0" / "metrics.csv").read_text()
    assert "val/rmse" in metrics


def test_init_from_starts_every_weight_from_a_trained_model(tmp_path):
    from tooltipnet.models.detector import TipDetector
    from tooltipnet.models.export import export_weights
    from tooltipnet.training.run import init_from_model

    cfg = load_config(TINY)
    torch.manual_seed(3)
    trained = _module(cfg)
    export_weights(TipDetector(trained.net, threads=None, fuse=False), tmp_path / "model")
    torch.manual_seed(4)
    fresh = _module(cfg)
    key = "head.1.weight"
    assert not torch.equal(fresh.net.state_dict()[key], trained.net.state_dict()[key])
    init_from_model(fresh.net, str(tmp_path / "model"))
    for name, tensor in trained.net.state_dict().items():
        assert torch.equal(fresh.net.state_dict()[name], tensor), name
    other = load_config(TINY, ["model.neck_channels=8"])
    with pytest.raises(InputError, match="does not fit this model"):
        init_from_model(_module(other).net, str(tmp_path / "model"))


# The test's own Trainer.validate below runs Lightning's pytree helper, whose torch 2.14 FutureWarning training
# itself filters (training/run.py, _quiet_lightning).
@pytest.mark.filterwarnings(r"ignore:`isinstance\(treespec, LeafSpec\)` is deprecated:FutureWarning")
def test_ddp_on_two_cpu_processes_scores_the_whole_validation_set_and_stops_together(tmp_path):
    """``--devices 2`` runs Lightning's DDP (gloo on the CPU, as a user's GPUs would run NCCL). Each rank sees a
    shard of the validation set; the score that picks the best checkpoint must be the whole set's, as one process
    would find it. The time budget is measured on each rank's own clock: unless the ranks share one, they stop at
    different steps and the run hangs. Only rank 0 talks."""
    import csv

    import lightning as L

    from tooltipnet.training.data import TipDataModule

    folder = write_synthetic_dataset(tmp_path / "d", 40, size=(128, 128))
    run = tmp_path / "run"
    # Lightning starts rank 1 by running the command line again, which "python -c" cannot give it: "-m" can.
    p = subprocess.Popen([sys.executable, "-m", "tooltipnet", "train", "--config", TINY, "--data", str(folder),
                          "--out", str(run), "--no-progress", "--devices", "2", "--set", "train.threads=1", "--set",
                          "train.epochs=40", "--set", "train.time_budget_min=0.08"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 0, out[-1500:]
    assert "Starting with 2 processes" in out and out.count("best checkpoint:") == 1, out[-1500:]
    assert out.count("time budget of 0.08 min reached") == 1
    rows = [r for r in csv.DictReader((run / "logs" / "csv" / "version_0" / "metrics.csv").open()) if r["val/rmse"]]
    last = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert last["epoch"] < 39  # the budget, not the epochs, ended it
    module = TipNetModule.load_from_checkpoint(run / "checkpoints" / "last.ckpt", map_location="cpu")
    cfg = load_config(run / "config.yaml")
    single = L.Trainer(accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                       enable_model_summary=False).validate(module, datamodule=TipDataModule(cfg, [str(folder)]),
                                                             verbose=False)[0]
    assert float(rows[-1]["val/rmse"]) == pytest.approx(single["val/rmse"], rel=1e-4, abs=1e-4)
    assert float(rows[-1]["val/accuracy"]) == pytest.approx(single["val/accuracy"])
