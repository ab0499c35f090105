"""`d2sr export RUN_DIR --format onnx|torchscript`: the command's arguments; the export and its
check are `d2sr.export`'s."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from d2sr.core.config import ConfigError, parse_command
from d2sr.export.exporter import export
from d2sr.export.formats import ExportFormat


@dataclass
class ExportConfig:
    """Export a run's policy (actor and normalisers, folded) to ONNX or TorchScript.

    Examples:
      d2sr export runs/reach --format onnx             # runs/reach/policy.onnx
      d2sr export runs/reach --format torchscript --out reach.ts.pt
      d2sr evaluate runs/reach/policy.onnx --episodes 100
    """

    source: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="RUN_DIR")]
    """Run directory (checkpoint.pt, else policy.pt), or a checkpoint.pt or policy.pt."""
    format: ExportFormat = "onnx"
    """onnx (onnxruntime; pip install 'd2sr[export]') or torchscript (torch.jit.load)."""
    out: Path | None = None
    """File to write (default: policy.onnx or policy.ts.pt in the run directory, else beside the policy file)."""

    def validate(self) -> None:
        if not self.source.exists():
            raise ConfigError(f"{self.source}: no such file or directory")
        if self.format == "onnx":
            for module in ("onnx", "onnxruntime", "onnxscript"):
                try:
                    __import__(module)
                except ImportError:
                    raise ConfigError(f"--format onnx needs {module}: pip install 'd2sr[export]'") from None


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_command(ExportConfig, argv, prog="d2sr export")
    sys.exit(export(cfg.source, cfg.format, cfg.out))
