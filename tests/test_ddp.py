"""DDP under torchrun, on CPU with the gloo backend (the code path multi-GPU training takes)."""
import json
import socket
import subprocess
import sys
from pathlib import Path

from physlabel.training.synthetic import write_synthetic_shards


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_ddp_trains_and_checkpoints(tmp_path):
    data = write_synthetic_shards(tmp_path / "data", train=16, validation=4, size=42, seed=0)
    torchrun = Path(sys.executable).with_name("torchrun")
    cmd = [str(torchrun), "--nproc-per-node", "2", "--master-addr", "127.0.0.1", "--master-port", str(_free_port()),
           "-m", "physlabel.cli.main", "train", str(data), "--out", str(tmp_path / "run"), "--backbone", "tiny",
           "--crop", "28", "--epochs", "2", "--batch-size", "2", "-q", "--num-workers", "0"]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records] == [1, 2]  # rank 0 alone logs and saves
    assert (tmp_path / "run" / "checkpoints" / "epoch-0002" / "model.safetensors").is_file()
