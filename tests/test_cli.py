"""The dpges command: every sub-command exists with its final name and --help works."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import pytest

from dpges.cli import COMMANDS, main
from dpges.configs import add_dataclass_arguments, config_to_dict, dataclass_from_args, field_docs

EXPECTED = {"synth", "colmap", "train", "eval", "render", "view", "serve", "bench", "demo", "fetch-weights",
            "export-web", "mesh"}


def test_all_final_command_names_exist():
    assert set(COMMANDS) == EXPECTED


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_each_help_works(name, capsys):
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert f"dpges {name}" in out


def test_top_level_help_lists_commands():
    out = subprocess.run([sys.executable, "-m", "dpges", "--help"], capture_output=True, text=True, check=True).stdout
    for name in EXPECTED:
        assert name in out


@dataclass
class _Cfg:
    """Example config."""

    data: Path
    """Where the data is."""
    steps: int = 10
    """How many steps."""
    mode: Literal["a", "b"] = "a"
    """Which mode."""
    fast: bool = False
    """Go fast."""
    limit: Optional[float] = None
    """An optional limit."""
    sizes: tuple[int, ...] = (1, 2)
    """Several sizes."""


def test_dataclass_parsing_roundtrip():
    import argparse

    docs = field_docs(_Cfg)
    assert docs["steps"] == "How many steps." and docs["data"] == "Where the data is."
    p = argparse.ArgumentParser()
    add_dataclass_arguments(p, _Cfg)
    cfg = dataclass_from_args(_Cfg, p.parse_args(["x", "--steps", "3", "--mode", "b", "--fast", "--limit", "2.5",
                                                  "--sizes", "4", "5", "6"]))
    assert cfg == _Cfg(data=Path("x"), steps=3, mode="b", fast=True, limit=2.5, sizes=(4, 5, 6))
    cfg = dataclass_from_args(_Cfg, p.parse_args(["y", "--no-fast", "--limit", "none"]))
    assert cfg.fast is False and cfg.limit is None and cfg.sizes == (1, 2)
    assert config_to_dict(cfg)["data"] == "y"
    with pytest.raises(SystemExit):
        p.parse_args(["x", "--mode", "c"])
    assert "How many steps." in p.format_help()
