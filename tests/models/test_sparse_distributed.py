"""Distributed SparseVHGPR training: two torchrun processes (gloo, DDP) fit what one does."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bucketfill.models import SparseSettings, SparseVHGPR

ARGS = ["--inducing", "10", "--steps", "60", "--batch", "64", "--init-points", "50",
        "--device", "cpu", "--seed", "3"]


def _csv(path: Path, n: int = 300) -> Path:
    rng = np.random.default_rng(0)
    x = rng.uniform(-2, 2, (n, 2))
    y = np.sin(2 * x[:, 0]) + 0.3 * x[:, 1] + (0.05 + 0.4 * (x[:, 0] > 0)) * rng.standard_normal(n)
    np.savetxt(path, np.column_stack([x, y]), delimiter=",", header="a,b,y", comments="")
    return path


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=300,
                          check=False)


@pytest.mark.slow
def test_two_torchrun_processes_give_the_hyperparameters_of_one(tmp_path: Path) -> None:
    data = _csv(tmp_path / "d.csv")
    proc = _run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                 "--nproc_per_node", "2", "-m", "bucketfill.models.distributed",
                 "--data", str(data), "--x-cols", "a,b", "--y-col", "y",
                 "--out", str(tmp_path / "ddp"), *ARGS], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["world_size"] == 2
    x = np.loadtxt(data, delimiter=",", skiprows=1)
    one = SparseVHGPR(num_inducing=10, seed=3, input_names=["a", "b"],
                      training=SparseSettings(max_steps=60, batch_size=64, init_points=50,
                                              device="cpu")).fit(x[:, :2], x[:, 2])
    two = SparseVHGPR.load(tmp_path / "ddp")
    assert two.fit_info_["world_size"] == 2 and one.fit_info_["world_size"] == 1
    h1, h2 = one.hyperparameters(), two.hyperparameters()
    for fn in ("f", "g"):
        np.testing.assert_allclose(h2[fn]["lengthscales"], h1[fn]["lengthscales"], rtol=1e-8)
        assert h2[fn]["outputscale"] == pytest.approx(h1[fn]["outputscale"], rel=1e-8)
    assert h2["mu0"] == pytest.approx(h1["mu0"], rel=1e-8)
    assert two.fit_report["stages"]["adam"]["iterations"] == 60
    assert two.bound_ == pytest.approx(one.bound_, rel=1e-8)
    for a, b in zip(one.predict(x[:, :2]), two.predict(x[:, :2]), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-7, atol=1e-9)


def test_distributed_entry_point_reports_a_missing_column_in_one_line(tmp_path: Path) -> None:
    data = _csv(tmp_path / "d.csv", n=20)
    proc = _run([sys.executable, "-m", "bucketfill.models.distributed", "--data", str(data),
                 "--x-cols", "a,zz", "--y-col", "y", "--out", str(tmp_path / "m")], tmp_path)
    assert proc.returncode == 2
    assert "no column(s) zz" in proc.stderr
    assert not (tmp_path / "m").exists()
