"""scripts/train_program.py: every leg of the committed program is a command hsm_train accepts,
and the ledger's judgement (the worst folder against the start) and tables."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def program_module():
    spec = importlib.util.spec_from_file_location("train_program", ROOT / "scripts" / "train_program.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["train_program"] = module
    spec.loader.exec_module(module)
    return module


def test_every_run_of_every_leg_is_an_hsm_train_command_line(program_module, tmp_path):
    """Bug caught: a leg with a misspelt option (``--unlabelled``) would fail only when its
    session starts it, an hour of a machine lost."""
    from hsm_ros.cli.train import build_parser

    tomllib = pytest.importorskip("tomllib")  # Python 3.11 and newer; the script needs it too
    program = tomllib.loads(program_module.PROGRAM.read_text())
    assert program["leg"] and len({leg["name"] for leg in program["leg"]}) == len(program["leg"])
    for leg in program["leg"]:
        assert leg["question"].strip() and leg["run"]
        for run in leg["run"]:
            command = program_module.run_command(run, program["defaults"], out=tmp_path / "run",
                                                 init=program_module.SHIPPED)
            args = build_parser().parse_args(command[3:])  # past "python -m hsm_ros.cli.train"
            assert args.init_weights == program_module.SHIPPED and args.validation_dataset


def test_a_candidate_wins_only_when_it_beats_the_start_on_every_folder(program_module):
    """Bug caught: judging by the mean ratio (``sum / 3``), which ships weights that trade one
    folder for another."""
    start = {"eth3d": 10.0, "middlebury": 9.0, "motorcycle": 10.0}
    trade = {"eth3d": 7.0, "middlebury": 9.5, "motorcycle": 9.0}
    better = {"eth3d": 9.5, "middlebury": 8.9, "motorcycle": 9.9}
    assert program_module.worst_ratio(trade, start) > 1 > program_module.worst_ratio(better, start)


def test_the_ledger_table_shows_each_candidate_at_every_stage_and_the_snapshot_noise(program_module):
    scores = {folder: {f"stage {k}": {"bad1": 1.0, "bad2": 2.0 * k, "bad4": 4.0 * k, "avgerr": 0.5}
                       for k in (1, 2, 3)} for folder in program_module.FOLDERS}
    snapshot = dict.fromkeys(program_module.FOLDERS, 10.0)
    entry = {"leg": "leg", "question": "why", "date": "2026-12-24", "wall_minutes": 1.0, "defaults": ["--x"],
             "machine": {"processor": "CPU", "cpus": 2, "cpu_flags": ["avx2"]},
             "start": {"weights": "w.pt", "sha256": "0" * 64, "scores": scores},
             "runs": [{"name": "a", "args": [], "threads": 1, "steps": 200, "seconds_per_step": 3.0, "skipped_steps": 0,
                       "snapshots": [{"step": 100, **snapshot}, {"step": 200, **dict(snapshot, eth3d=11.5)}]}],
             "candidates": [{"name": "a step 100", "run": "a", "scores": scores, "worst_ratio": 1.0}],
             "best": "a step 100",
             "verdict": "no candidate beats the start on every folder"}
    text = program_module.markdown([entry])
    # The lever table: the mean change over the snapshots and their range, against the start's 6.00 / 12.00.
    assert "| leg | a | 200 | +4.75 (+4.00 to +5.50) | -2.00 (-2.00 to -2.00) | -2.00 (-2.00 to -2.00) | 1.000 |" in text
    assert "| **a step 100** | 2.00 / 4.00 / 6.00 | 4.00 / 8.00 / 12.00 | 4.00 / 8.00 / 12.00 | 1.000 |" in text
    assert "eth3d 1.50, middlebury 0.00, motorcycle 0.00 points" in text
