"""The ``mitk`` command imports only what the chosen sub-command needs.

``mitk merge``, ``mitk register`` and ``mitk inspect`` (their ``--help`` and their runs) must
not import Prefect, SciPy or Open3D; ``mitk --help`` lists every command with its help line
without importing any command module. Checked on ``sys.modules`` of a fresh interpreter after
the command ran (deterministic; the timings are bench/bench_cli.py's).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest
import tifffile

from flows import cli
from mitk_ops.simulate import simulate_stack
from tests.conftest import MI_FRAME

HEAVY = ("prefect", "scipy", "open3d")
ROOT = Path(__file__).resolve().parents[1]

# runs `mitk ARGV` through the real entry point, then prints the top-level packages loaded
_PROBE = """
import json, sys
from flows.cli import main
try:
    status = main(json.loads(sys.argv[1]))
except SystemExit as exc:
    status = exc.code
print(json.dumps({"status": status, "modules": sorted({m.split('.')[0] for m in sys.modules})}))
"""


def loaded_after(*argv: str) -> tuple[int, set[str]]:
    """Exit status of ``mitk ARGV`` in a fresh interpreter and the packages it imported."""
    result = subprocess.run(
        [sys.executable, "-c", _PROBE, json.dumps([str(a) for a in argv])],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    report = json.loads(result.stdout.strip().splitlines()[-1])
    return report["status"], set(report["modules"])


@pytest.fixture(scope="module")
def small_stack(tmp_path_factory) -> list[Path]:
    """Three 128x128 images of a rough rock, written as TIFF."""
    folder = tmp_path_factory.mktemp("stack")
    stack = simulate_stack(n_images=3, binning=8, seed=5)
    paths = [folder / f"image_{i}.tif" for i in range(3)]
    for path, image in zip(paths, stack.images, strict=True):
        tifffile.imwrite(path, image)
    return paths


@pytest.mark.parametrize("command", ["merge", "register", "inspect"])
def test_help_of_a_2d_command_imports_no_heavy_package(command):
    status, modules = loaded_after(command, "--help")
    assert status == 0
    assert not modules & {*HEAVY, "numpy", "cv2"}, modules & {*HEAVY, "numpy", "cv2"}


@pytest.mark.slow
def test_merge_run_imports_no_prefect_scipy_or_open3d(small_stack, tmp_path):
    out = tmp_path / "merged.tif"
    status, modules = loaded_after("merge", *small_stack, "--out", out, "--quiet")
    assert status == 0 and tifffile.imread(out).shape == (128, 128)
    # the shadow check ran (default on) and found nothing to correct
    assert "cv2" in modules and not modules & set(HEAVY), modules & set(HEAVY)


@pytest.mark.slow
def test_register_run_imports_no_prefect_scipy_or_open3d(small_stack, tmp_path):
    status, modules = loaded_after("register", *small_stack, "--out", tmp_path, "--quiet")
    assert status == 0 and (tmp_path / "registration.json").exists()
    assert not modules & set(HEAVY), modules & set(HEAVY)


@pytest.mark.slow
def test_inspect_run_imports_no_prefect_scipy_or_open3d():
    status, modules = loaded_after("inspect", MI_FRAME, "--stacks", "--pixels")
    assert status == 0
    assert not modules & set(HEAVY), modules & set(HEAVY)


def test_top_level_help_lists_every_command_without_importing_one():
    status, modules = loaded_after("--help")
    assert status == 0 and "flows" in modules and not modules & {*HEAVY, "numpy"}
    result = subprocess.run(
        [sys.executable, "-m", "flows.cli", "--help"], capture_output=True, text=True, cwd=ROOT
    )
    listing = " ".join(result.stdout.split())  # argparse wraps long help lines
    for name, help_line in cli.COMMANDS.items():
        assert f"{name} {help_line}" in listing, name


def test_every_command_module_is_listed_and_registers_its_own_name():
    modules = {
        p.stem.replace("_", "-")
        for p in (ROOT / "flows" / "commands").glob("*.py")
        if not p.stem.startswith("_")
    }
    assert modules == set(cli.COMMANDS)
    for name in cli.COMMANDS:
        subparsers = argparse.ArgumentParser().add_subparsers()
        cli.command_module(name).register(subparsers)
        assert list(subparsers.choices) == [name]


def test_chosen_command_is_the_first_word_and_help_before_it_wins():
    assert cli.chosen_command(["merge", "a.tif", "--out", "m.tif"]) == "merge"
    assert cli.chosen_command(["--help", "merge"]) is None
    assert cli.chosen_command(["--version"]) is None
    assert cli.chosen_command(["nonsense", "merge"]) is None
    parser = cli.build_parser("merge")
    args = parser.parse_args(["merge", "a.tif", "--out", "m.tif"])
    assert args.command == "merge" and args.images == ["a.tif"]
    with pytest.raises(SystemExit):
        cli.build_parser(None).parse_args(["nonsense"])
