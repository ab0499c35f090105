"""`d2sr export`: a policy folded with its normalisers into ONNX and TorchScript, checked at
export time, run where d2sr cannot be imported, and evaluated by `d2sr evaluate FILE`."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from support.data import fake_run
from support.processes import run_d2sr as d2sr

# A FetchReach episode with the exported file only: numpy, gymnasium and the runtime; d2sr blocked.
WITHOUT_D2SR = """
import sys
sys.modules["d2sr"] = None  # any `import d2sr` now fails
import gymnasium as gym, gymnasium_robotics, numpy as np
path, fmt = sys.argv[1], sys.argv[2]
if fmt == "onnx":
    import onnxruntime
    session = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
    act = lambda o, g: session.run(["action"], {"observation": o, "desired_goal": g})[0]
else:
    import torch
    module = torch.jit.load(path)
    act = lambda o, g: module(torch.from_numpy(o), torch.from_numpy(g)).detach().numpy()
gym.register_envs(gymnasium_robotics)
env = gym.make("FetchReach-v4")
successes = 0
for seed in range(5):
    obs, _ = env.reset(seed=seed)
    for _ in range(50):
        action = act(obs["observation"][None].astype(np.float32), obs["desired_goal"][None].astype(np.float32))[0]
        obs, _, _, _, info = env.step(action)
    successes += int(info["is_success"])
try:
    import d2sr
    print("d2sr imported")
except ImportError:
    pass
print(successes)
"""


EXPORTER_NOISE = (
    "torchvision is not installed",
    "`isinstance(treespec, LeafSpec)` is deprecated",
    "# The axis name: batch will not be used",
    "AdroitHandRelocateDense-v1",
)


@pytest.mark.slow
@pytest.mark.parametrize(("fmt", "name"), [("onnx", "policy.onnx"), ("torchscript", "policy.ts.pt")])
def test_an_exported_policy_solves_reach_without_d2sr_and_evaluates_as_its_checkpoint(
    tmp_path: Path, fmt: str, name: str
) -> None:
    if fmt == "onnx":
        pytest.importorskip("onnxruntime")
    run = fake_run(tmp_path / "reach")
    out = d2sr("export", str(run), "--format", fmt, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(f"wrote {run / name}: d2sr on FetchReach-v4, epoch 7; max |action difference| ")
    assert "observations (4 fresh episodes of random actions)" in out.stdout  # the fake run has no episode log
    for noise in EXPORTER_NOISE:  # torch's notices about itself, gymnasium-robotics' about Adroit
        assert noise not in out.stderr, out.stderr
    difference = float(out.stdout.split("difference| ")[1].split()[0])
    assert difference <= 1e-5

    alone = subprocess.run(
        [sys.executable, "-c", WITHOUT_D2SR, str(run / name), fmt], capture_output=True, text=True, timeout=300
    )
    assert alone.returncode == 0, alone.stderr[-3000:]
    assert alone.stdout.strip().splitlines()[-1] == "5"  # the expert reaches every goal, from the file alone
    assert "d2sr imported" not in alone.stdout

    exported = json.loads(d2sr("evaluate", str(run / name), "--episodes", "6", "--seed", "4", "--json").stdout)
    checkpoint = json.loads(d2sr("evaluate", str(run), "--episodes", "6", "--seed", "4", "--json").stdout)
    # The same episodes and successes; the distance agrees to float32 rounding of the actions.
    assert exported["mean_final_distance"] == pytest.approx(checkpoint["mean_final_distance"], abs=1e-6)
    assert exported == {
        **checkpoint,
        "policy": "exported",
        "run_seed": None,
        "mean_final_distance": exported["mean_final_distance"],
    }


def test_export_and_evaluate_refuse_what_they_cannot_use(tmp_path: Path) -> None:
    out = d2sr("export", str(tmp_path / "missing"))
    assert out.returncode == 2 and "no such file or directory" in out.stderr
    out = d2sr("export", str(tmp_path))
    assert out.returncode == 2 and "neither checkpoint.pt nor policy.pt" in out.stderr
    fake = tmp_path / "junk.onnx"
    fake.write_bytes(b"not a model")
    out = d2sr("evaluate", str(fake), "--episodes", "1")
    assert out.returncode == 2 and f"{fake}: not an exported policy" in out.stderr, out.stderr
    (tmp_path / "tiny.toml").write_text("")
    out = d2sr("evaluate", str(tmp_path / "tiny.toml"), "--episodes", "1")
    assert out.returncode == 2 and f"{tmp_path / 'tiny.toml'}: not a d2sr policy file" in out.stderr, out.stderr


def test_the_onnx_exporter_keeps_its_notices_about_itself_and_lets_real_warnings_through(tmp_path: Path) -> None:
    pytest.importorskip("onnxscript")
    from d2sr.api import load_policy
    from d2sr.export.formats import EXPORTER_LOGGER, quiet_exporter, write

    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append  # type: ignore[method-assign]
    exporter = logging.getLogger(EXPORTER_LOGGER)
    exporter.addHandler(handler)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            write(load_policy(fake_run(tmp_path / "reach")).shipped, "onnx", tmp_path / "policy.onnx")
            with quiet_exporter():  # what is not the exporter's notice about itself passes
                warnings.warn("a real one", UserWarning, stacklevel=1)
                warnings.warn("`isinstance(treespec, LeafSpec)` is deprecated", UserWarning, stacklevel=1)
                exporter.warning("torchvision::nms has no ONNX function")
    finally:
        exporter.removeHandler(handler)
    assert (tmp_path / "policy.onnx").is_file()
    warned = [(str(w.message), w.category) for w in caught]
    logged = [r.getMessage() for r in records]
    assert [m for m, _ in warned if any(noise in m for noise in EXPORTER_NOISE)] == [
        "`isinstance(treespec, LeafSpec)` is deprecated"  # the one above: a UserWarning, not torch.export's own
    ]
    assert warned[-2:] == [("a real one", UserWarning), ("`isinstance(treespec, LeafSpec)` is deprecated", UserWarning)]
    assert logged == ["torchvision::nms has no ONNX function"]
