"""The ``carrl`` command: every subcommand's --help, a tiny real run of each, and bad input
refused before any work (the work itself replaced by a function that fails the test if called)."""

from __future__ import annotations

import argparse
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import rerun.chunk as rrc

from carrl import cli
from carrl import models as M
from carrl.cli import build_parser, main
from carrl.domains.collision_avoidance import SENSED_POSITION, paper_cases
from carrl.domains.collision_avoidance.rollouts import rollout
from carrl.experiments.stats import summarize, summary_text
from carrl.experiments.sweep import SweepConfig, sweep
from carrl.policy import CARRLPolicy
from carrl.threats.perturbations import UniformNoise
from carrl.training import train as T
from carrl.training.train import CONFIGS, trained_steps

COMMANDS = sorted(build_parser()._subparsers._group_actions[0].choices)  # type: ignore[union-attr]


def test_the_subcommands_users_need_are_there() -> None:
    assert {"train", "card", "sweep", "record"} <= set(COMMANDS)


@pytest.mark.parametrize("argv", [[], *([c] for c in COMMANDS)])
def test_help_exits_0(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        main([*argv, "--help"])
    assert done.value.code == 0
    assert "usage: carrl" in capsys.readouterr().out


def test_every_option_has_help() -> None:
    parsers = build_parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    for name, parser in parsers.items():
        for action in parser._actions:
            if not isinstance(action, argparse._HelpAction):
                assert action.help, f"carrl {name} {'/'.join(action.option_strings)} has no help"


def _must_not_run(*args: object, **kwargs: object) -> None:
    raise AssertionError("the work started before the arguments were checked")


def _error_line(capsys: pytest.CaptureFixture[str]) -> str:
    """The one line a refused command printed on stderr (argparse adds its usage above it)."""
    err = capsys.readouterr().err.strip().splitlines()
    assert err and "Traceback" not in "\n".join(err)
    return err[-1]


def test_ctrl_c_is_one_line_and_status_130(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "sweep", interrupted)
    assert main(["sweep", "cartpole", "--episodes", "1", "--no-cache"]) == 130
    assert capsys.readouterr().err == "carrl sweep: interrupted\n"


_SAYS_WHEN_IT_SWEEPS = """
import sys
from carrl import cli
real = cli.sweep
def sweep(*args, **kwargs):
    print("sweeping", file=sys.stderr, flush=True)
    return real(*args, **kwargs)
cli.sweep = sweep
raise SystemExit(cli.main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_ctrl_c_in_a_real_process() -> None:
    """SIGINT to a process running the command, once its sweep has started: one line, exit
    status 130 (the sweep is wrapped only to say when it starts)."""
    process = subprocess.Popen(
        [sys.executable, "-c", _SAYS_WHEN_IT_SWEEPS, "sweep", "collision-avoidance", "--eps",
         "0.1", "--seeds", "0", "1", "2", "3", "4", "--episodes", "100", "--no-cache"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    assert process.stderr is not None
    assert process.stderr.readline() == "sweeping\n"
    time.sleep(1.0)  # inside the episodes
    process.send_signal(signal.SIGINT)
    err = process.communicate(timeout=60)[1]
    assert process.returncode == 130, err
    assert err == "carrl sweep: interrupted\n"


@pytest.mark.slow
def test_python_dash_m_carrl_runs_the_command() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "carrl", "--help"], capture_output=True, text=True, check=True
    )
    assert all(command in out.stdout for command in COMMANDS)


# ---------------------------------------------------------------------------- train


def test_train_into_a_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["train", "cartpole", "--steps", "300", "--seed", "1", "--out", str(tmp_path)]
    assert main([*argv, "--no-progress"]) == 0
    assert str(tmp_path / "cartpole_dqn.zip") in capsys.readouterr().out
    assert json.loads((tmp_path / "cartpole_dqn_training.json").read_text())["seed"] == 1


def test_train_reports_the_steps_sb3_trains(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """SB3 trains whole rollouts (256 steps for CartPole): 300 asked for trains 512, and the bar,
    the message and the record all say 512 (SB3's own bar ended at 512/300)."""
    bars: list[tuple[float, float]] = []
    end = T._ProgressBar._on_training_end

    def seen(self: T._ProgressBar) -> None:
        bars.append((self.pbar.n, self.pbar.total))
        end(self)

    monkeypatch.setattr(T._ProgressBar, "_on_training_end", seen)
    assert main(["train", "cartpole", "--steps", "300", "--out", str(tmp_path)]) == 0
    assert bars == [(512, 512)]
    assert "512 steps (300 asked for; SB3 trains whole rollouts, 256 steps each)" in \
        capsys.readouterr().out
    assert json.loads((tmp_path / "cartpole_dqn_training.json").read_text())[
        "total_timesteps"] == 512


def test_trained_steps_is_what_the_shipped_run_trained() -> None:
    config = CONFIGS["cartpole"]
    record = json.loads(M.shipped("cartpole").files().record.read_text())
    assert trained_steps(config, config.total_timesteps) == record["total_timesteps"] == 60_160
    assert trained_steps(config, 5_000) == 5_120 and trained_steps(config, 5_120) == 5_120
    assert trained_steps(CONFIGS["collision-avoidance"], 400_000) == 400_000  # 8 envs x 1


def test_train_defaults_to_a_run_folder_and_ship_says_so(
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    shipped_copy: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("CARRL_CACHE_DIR", str(tmp_path / "cache"))
    folder = shipped_copy
    before = (folder / "cartpole_dqn.zip").read_bytes()
    assert main(["train", "cartpole", "--steps", "300", "--no-progress"]) == 0
    (run,) = (tmp_path / "cache" / "runs").iterdir()
    assert (run / "cartpole_dqn.zip").is_file()
    assert (folder / "cartpole_dqn.zip").read_bytes() == before
    capsys.readouterr()
    assert main(["train", "cartpole", "--steps", "300", "--ship", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "shipped into the package data" in out and "carrl card cartpole --ship" in out
    assert (folder / "cartpole_dqn.zip").read_bytes() != before


def test_train_and_card_bad_input(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit):
        main(["train", "pong"])
    with pytest.raises(SystemExit):
        main(["train", "cartpole", "--out", str(tmp_path), "--ship"])
    assert main(["train", "cartpole", "--steps", "0", "--out", str(tmp_path)]) == 2
    assert "steps must be a positive int" in capsys.readouterr().err
    monkeypatch.setattr(M, "MODELS_DIR", tmp_path / "cartpole_dqn.zip" / "models")
    (tmp_path / "cartpole_dqn.zip").write_text("a file, not a folder")
    assert main(["train", "cartpole", "--steps", "300", "--ship"]) == 2
    assert "cannot write the shipped models' folder" in capsys.readouterr().err
    assert main(["card", "cartpole", "--ship"]) == 2
    assert "cannot write the shipped models' folder" in capsys.readouterr().err


# ---------------------------------------------------------------------------- card


def test_card_markdown_only_rewrites_the_markdown(
    shipped_copy: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = shipped_copy
    shipped_text = (Path(M.__file__).parent / "data" / "models" / "cartpole_dqn.md").read_text()
    (folder / "cartpole_dqn.md").write_text("edited by hand")
    assert main(["card", "cartpole", "--markdown-only"]) == 0  # printed, nothing written
    assert capsys.readouterr().out == shipped_text
    assert (folder / "cartpole_dqn.md").read_text() == "edited by hand"
    assert main(["card", "cartpole", "--markdown-only", "--ship"]) == 0
    assert (folder / "cartpole_dqn.md").read_text() == shipped_text
    assert str(folder / "cartpole_dqn.md") in capsys.readouterr().out


def test_card_of_the_shipped_model_writes_a_copy_unless_ship(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, shipped_copy: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The README's `carrl card collision-avoidance` rewrote the package's card (and dropped its
    benchmark section); now it cards a copy in a run folder and keeps the section."""
    monkeypatch.setenv("CARRL_CACHE_DIR", str(tmp_path / "cache"))
    shipped_card = shipped_copy / "collision_avoidance_dqn.json"
    before = shipped_card.read_bytes()
    argv = ["card", "collision-avoidance", "--seeds", "0", "--episodes", "4"]  # 4 opponents
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert shipped_card.read_bytes() == before
    (run,) = (tmp_path / "cache" / "runs").iterdir()
    assert run.name.startswith("collision-avoidance-card-")
    card = json.loads((run / "collision_avoidance_dqn.json").read_text())
    assert card["evaluation"]["episodes_per_seed"] == 4
    assert card["benchmark"] == json.loads(before)["benchmark"] is not None
    assert f"wrote {run / 'collision_avoidance_dqn.json'}" in out
    assert "benchmark section kept from the replaced card (same archive)" in out
    assert "the shipped card is unchanged" in out
    M.load_model(run / "collision_avoidance_dqn.zip")  # a whole model folder: archive and card


def test_card_ship_and_a_benchmark_that_no_longer_belongs(
    shipped_copy: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shipped_card = shipped_copy / "cartpole_dqn.json"
    card = json.loads(shipped_card.read_text())
    card["benchmark"] = {"steps": 1, "n_envs_batched": 1, "single_steps_per_s": 1.0,
                         "batched_steps_per_s": 1.0, "speedup": 1.0}
    card["sha256"] = "0" * 64  # the card of another archive
    shipped_card.write_text(json.dumps(card))
    assert main(["card", "cartpole", "--ship", "--seeds", "0", "--episodes", "2"]) == 0
    assert "no benchmark section (pass --benchmark" in capsys.readouterr().out
    card = json.loads(shipped_card.read_text())
    assert card["benchmark"] is None and card["evaluation"]["seeds"] == [0]


def test_card_bad_input_before_any_work(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("CARRL_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(cli, "write_card", _must_not_run)
    for argv, message in [
        (["--seeds", "-1"], "expected an integer >= 0"),
        (["--episodes", "0"], "expected an integer >= 1"),
        (["--folder", str(tmp_path), "--ship"], "not allowed with argument"),
    ]:
        with pytest.raises(SystemExit) as done:
            main(["card", "cartpole", *argv])
        assert done.value.code == 2 and message in _error_line(capsys)
    assert main(["card", "collision-avoidance", "--seeds", "9"]) == 2
    assert "seed" in _error_line(capsys)
    assert main(["card", "cartpole", "--benchmark", str(tmp_path / "none.json")]) == 2
    assert "none.json" in _error_line(capsys)
    assert main(["card", "cartpole", "--folder", str(tmp_path)]) == 2
    assert "no model cartpole_dqn.zip in" in _error_line(capsys)
    assert not (tmp_path / "cache" / "runs").exists()  # no run folder for a refused card


def test_card_of_a_run_folder(tmp_path: Path) -> None:
    argv = ["train", "cartpole", "--steps", "300", "--out", str(tmp_path), "--no-progress"]
    assert main(argv) == 0
    bench = tmp_path / "bench.json"
    bench.write_text(json.dumps({"steps": 10, "n_envs_batched": 8, "single_steps_per_s": 1.0,
                                 "batched_steps_per_s": 3.0, "speedup": 3.0}))
    argv = ["card", "cartpole", "--folder", str(tmp_path), "--seeds", "0", "--episodes", "2"]
    assert main([*argv, "--benchmark", str(bench)]) == 0
    card = json.loads((tmp_path / "cartpole_dqn.json").read_text())
    assert card["evaluation"]["seeds"] == [0] and card["evaluation"]["episodes_per_seed"] == 2
    assert card["benchmark"]["speedup"] == 3.0
    M.load_model(tmp_path / "cartpole_dqn.zip")  # the card leaves the archive loadable


# ---------------------------------------------------------------------------- sweep


def test_sweep_writes_the_rows_sweep_returns(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "rows.csv"
    argv = ["sweep", "cartpole", "--eps", "0", "0.02", "--perturbation", "none", "uniform:0.25",
            "--seeds", "0", "1", "--episodes", "3", "--no-cache", "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "24 episodes" in printed
    expected = sweep(SweepConfig("cartpole", "cartpole", eps=(0.0, 0.02),
                                 perturbations=[("none", 0.0), ("uniform", 0.25)], seeds=(0, 1),
                                 episodes=3), cache=False, progress=False)
    pd.testing.assert_frame_equal(pd.read_csv(out), expected, check_dtype=False)
    summary = summarize(expected, by=["perturbation", "magnitude", "eps"],
                        metrics=cli.SUMMARY_METRICS)
    assert summary_text(summary, cli.SUMMARY_METRICS, 1).to_string(index=False) in printed
    rate = summary["collided_mean"].iloc[-1]
    goal, collision = re.findall(r"(\d+\.\d) \[\d+\.\d, \d+\.\d\]", printed.splitlines()[-3])[-2:]
    assert float(collision) == pytest.approx(100 * rate, abs=0.05)  # in %, like the cards
    assert "goal %" in printed and "collision %" in printed and "rates in %" in printed


def test_sweep_parquet_and_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = M.shipped("collision-avoidance").files().model
    out = tmp_path / "rows.parquet"
    argv = ["sweep", str(model), "--domain", "collision-avoidance", "--eps", "0.1",
            "--perturbation", "fgst:0.23", "--seeds", "0", "--episodes", "2", "--opponent",
            "adversarial", "--adversarial-c", "-1", "--no-cache", "--out", str(out)]
    assert main(argv) == 0
    df = pd.read_parquet(out)
    assert len(df) == 2 and set(df["perturbation"]) == {"fgst"} and set(df["eps"]) == {0.1}
    assert set(df["opponent"]) == {"adversarial"}
    assert main(["sweep", "collision-avoidance", "--opponent", "adversarial",
                 "--adversarial-c", "2", "--episodes", "1"]) == 2
    assert "adversarial_c must be a number in [-1, 1]" in capsys.readouterr().err
    assert main(["sweep", str(model), "--episodes", "1"]) == 2
    assert "--domain is needed" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["sweep", "cartpole", "--perturbation", "fgst"])


def test_sweep_output_checked_before_the_sweep(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(cli, "sweep", _must_not_run)
    (tmp_path / "somedir.csv").mkdir()
    (tmp_path / "afile").write_text("a file")
    (tmp_path / "old.csv").write_text("rows of an earlier run")
    argv = ["sweep", "cartpole", "--episodes", "1", "--no-cache", "--out"]
    for out, message in [
        ("x.unknownext", "must end in .csv or .parquet"),
        ("somedir.csv", "is a folder; give a file name inside it"),
        ("afile/x.csv", "is a file, so"),
        ("old.csv", "exists; choose another name, or replace it (--overwrite"),
    ]:
        assert main([*argv, str(tmp_path / out)]) == 2, out
        assert message in _error_line(capsys)
    assert main([*argv[:-1], "--eps", "nan"]) == 2
    assert "eps must be finite and >= 0" in _error_line(capsys)
    with pytest.raises(SystemExit):
        main([*argv[:-1], "--jobs", "0"])
    assert "positive number of processes" in _error_line(capsys)
    assert (tmp_path / "old.csv").read_text() == "rows of an earlier run"
    monkeypatch.setattr(cli, "sweep", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
    assert main([*argv, str(tmp_path / "old.csv"), "--overwrite"]) == 130  # got to the sweep


# ---------------------------------------------------------------------------- record


def _actions(path: Path) -> list[float]:
    for chunk in rrc.RrdReader(path).stream().to_chunks():
        if chunk.entity_path == "/decision/action":
            table = chunk.to_record_batch().to_pydict()
            values = [row for row in table.values() if isinstance(row[0], list)][0]
            return [float(v[0]) for v in values]
    raise AssertionError("no decision/action entity")


def test_record_carrl_under_noise(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "sub" / "episode.rrd"
    argv = ["record", str(path), "--eps", "0.1", "--noise", "0.2", "--seed", "3", "--case", "1"]
    assert main(argv) == 0
    assert path.is_file() and str(path) in capsys.readouterr().out
    entities = {chunk.entity_path for chunk in rrc.RrdReader(path).stream().to_chunks()}
    assert "/world/eps_box" in entities and "/q_lower/-30deg" in entities
    policy = CARRLPolicy(M.load_model("collision-avoidance"), 0.1, sensor=SENSED_POSITION)
    runs = rollout(policy, paper_cases(3, 2)[1:], "noncoop", UniformNoise(0.2, SENSED_POSITION),
                   keys=[[3, 1]])
    steps = int(runs.steps[0])
    np.testing.assert_array_equal(_actions(path), runs.actions[:steps, 0])


def test_record_the_dqn(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "dqn.rrd"
    assert main(["record", str(path), "--opponent", "orca"]) == 0
    assert "against orca" in capsys.readouterr().out
    entities = {chunk.entity_path for chunk in rrc.RrdReader(path).stream().to_chunks()}
    assert "/world/eps_box" not in entities and not any("q_lower" in e for e in entities)
    with pytest.raises(SystemExit):
        main(["record", str(path), "--case", "-1", "--overwrite"])


@pytest.mark.parametrize("argv, message", [
    (["--noise", "nan"], "expected a finite number >= 0 (0: none), got 'nan'"),
    (["--noise", "-1"], "expected a finite number >= 0 (0: none), got '-1'"),
    (["--noise", "inf"], "expected a finite number >= 0"),
    (["--eps", "nan"], "expected a finite number >= 0"),
    (["--seed", "-1"], "expected an integer >= 0"),
    (["--case", "x"], "expected an integer >= 0"),
])
def test_record_refuses_bad_numbers(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--noise nan` used to record a noise-free episode with exit status 0."""
    path = tmp_path / "episode.rrd"
    with pytest.raises(SystemExit) as done:
        main(["record", str(path), *argv])
    assert done.value.code == 2 and message in _error_line(capsys)
    assert not path.exists()


def test_record_output_checked_before_work(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(cli, "load_model", _must_not_run)
    (tmp_path / "old.rrd").write_bytes(b"an earlier recording")
    for out, message in [("episode.mp4", "must end in .rrd"), ("old.rrd", "exists")]:
        assert main(["record", str(tmp_path / out)]) == 2
        assert message in _error_line(capsys)
    assert main(["record", str(tmp_path / "x.rrd"), "--seed", "99"]) == 2  # no such case file
    assert "99" in _error_line(capsys)


# ---------------------------------------------------------------------------- results


@pytest.mark.slow
def test_results_verifies_the_shipped_rows(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["results", "highway", "--kinds", "none"]) == 0
    assert "recomputed rows equal the shipped ones" in capsys.readouterr().out
    assert main(["results", "highway", "--kinds", "gauss"]) == 2
    assert "kinds must be" in capsys.readouterr().err
    assert main(["results", "highway", "--seeds", "9"]) == 2  # refused before any episode
    assert "not [9]" in capsys.readouterr().err


def test_results_bad_input_before_any_episode(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--seeds 9` (not in the table) once recomputed for 30 s and then called the rows stale."""
    monkeypatch.setattr("carrl.experiments.results._rows", _must_not_run)
    monkeypatch.setattr(cli, "ship_results", _must_not_run)
    assert main(["results", "highway", "--seeds", "9"]) == 2
    assert "the shipped 'highway' table has seeds [0, 1, 2, 3, 4], not [9]" in _error_line(capsys)
    assert main(["results", "highway", "--regenerate", "--seeds", "1"]) == 2
    assert "--seeds choose what a check recomputes" in _error_line(capsys)
    with pytest.raises(SystemExit):
        main(["results", "highway", "--episodes", "0"])
    assert "expected an integer >= 1" in _error_line(capsys)


def test_sweep_a_highway_model(capsys: pytest.CaptureFixture[str]) -> None:
    """The shipped highway model names its domain; its rows carry the mean speed."""
    argv = ["sweep", "highway", "--eps", "0", "1", "--perturbation", "uniform:2", "--seeds", "0",
            "--episodes", "1", "--no-cache"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "uniform" in out and out.count("\n") >= 3
