"""Issue 13: nothing a user does makes the command line lie, crash or lose a result.

Ctrl-C keeps what was computed; output paths are checked before any work; every file is
written whole (summary last); OS errors are messages; small things a user notices.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import maglev
from orchestrator import engines
from orchestrator.cli import DEFAULT_SCENARIO, DEFAULT_STABILITY_FILE, build_parser, main
from orchestrator.results import EXIT_BAD_INPUT, EXIT_DIVERGED, EXIT_OK, RUN_FILES, RunResult, summarize, timeseries_figure

REPO = Path(__file__).resolve().parents[1]


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def with_sigint_ignored(command: list[str]) -> list[str]:
    """``command`` started as ``nohup`` or ``&`` in a script start it: with SIGINT ignored
    (inherited through exec), so that a test passes whatever the shell that runs pytest does."""
    launcher = "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); os.execv(sys.argv[1], sys.argv[1:])"
    return [sys.executable, "-c", launcher, *command]


# --- item 1: Ctrl-C during a run ------------------------------------------------------------------
# A SIGINT sent from another thread while the run is in its 300th step: it reaches the main
# thread wherever it is, most often inside the Python code of an FMU (cosim) or a kernel call.
INTERRUPT_SCRIPT = """
import os, signal, sys, threading
signal.signal(signal.SIGINT, signal.default_int_handler)  # as a terminal has it, whatever started this process
import orchestrator.{module} as target
original, calls = target.{function}, [0]
def patched(*args, **kwargs):
    calls[0] += 1
    if calls[0] == 300:
        threading.Timer(0.0, os.kill, (os.getpid(), signal.SIGINT)).start()
    return original(*args, **kwargs)
target.{function} = patched
from orchestrator.cli import main
sys.exit(main(["run", {scenario!r}, "--engine", {engine!r}, "--out", {out!r}, "--quiet"]))
"""


@pytest.mark.parametrize(
    ("engine", "module", "function"),
    [("cosim", "master", "CoSimulation.macro_step"), ("monolithic", "monolithic", "_rk4_step")],
)
def test_ctrl_c_stops_the_run_and_keeps_what_was_computed(tmp_path: Path, engine: str, module: str, function: str) -> None:
    scenario = write(tmp_path, "long.toml", "[run]\nrun_length_m = 300.0\n[guideway]\nn_spans = 13\n")
    out = tmp_path / "out"
    script = INTERRUPT_SCRIPT.format(module=module, function=function, scenario=str(scenario), engine=engine, out=str(out))
    proc = subprocess.run(
        with_sigint_ignored([sys.executable, "-c", script]), capture_output=True, text=True, cwd=REPO, timeout=300
    )
    assert proc.returncode == 130, proc.stderr
    assert "interrupted" in proc.stderr and "fmi2" not in proc.stderr and "Traceback" not in proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    rows = np.loadtxt(out / "timeseries.csv", delimiter=",", skiprows=1)
    full = int(round(300.0 / (300 / 3.6) / 1e-3)) + 1
    assert 250 <= len(rows) < full  # what was computed up to the Ctrl-C (near step 300), not the whole run
    assert summary["sim_time_s"] == pytest.approx(rows[-1, 0])
    assert (out / "timeseries.png").is_file()


def test_a_sweep_does_not_store_an_interrupted_run_as_done(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from orchestrator.sweep import RunSpec, execute_run, make_spec

    base = maglev.Scenario("s", run={"run_length_m": 25.0}, guideway={"n_spans": 3, "monitor_span": 1})
    spec: RunSpec = make_spec(base, {"run.speed_kmh": 300.0}, "monolithic", False)
    real = engines.run

    def interrupted(*args, **kwargs) -> RunResult:
        result = real(*args, **kwargs)
        result.interrupted = True
        return result

    monkeypatch.setattr(engines, "run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        execute_run(spec)


# --- item 3: output paths checked before any work, OS errors as messages --------------------------
@pytest.fixture
def no_work(monkeypatch: pytest.MonkeyPatch):
    """Any run, build or export started fails the test (the command got past its checks)."""

    def forbidden(*args, **kwargs):
        raise AssertionError("work started before the output path was checked")

    monkeypatch.setattr(engines, "run", forbidden)
    monkeypatch.setattr("fmus.build.build_all", forbidden)
    monkeypatch.setattr("orchestrator.ssp.export_ssp", forbidden)
    monkeypatch.setattr("orchestrator.sweep.runner.run_sweep", forbidden)
    monkeypatch.setattr("orchestrator.sweep.stability.run_stability", forbidden)


@pytest.mark.parametrize(
    "command",
    [
        ["run", "{scenario}", "--engine", "monolithic", "--out", "{bad}"],
        ["compare", "{scenario}", "--out", "{bad}"],
        ["sweep", "{sweep}", "--workers", "1", "--out", "{bad}"],
        ["stability", "{stability}", "--workers", "1", "--out", "{bad}"],
        ["build", "--out", "{bad}"],
        ["export-ssp", "{scenario}", "--out", "{bad}/x.ssp"],
    ],
)
def test_unwritable_output_is_refused_before_any_work(tmp_path: Path, command: list[str], no_work, capsys) -> None:
    scenario = write(tmp_path, "s.toml", "[run]\nrun_length_m = 25.0\n[guideway]\nn_spans = 3\n")
    sweep = write(tmp_path, "sw.toml", 'base = "s.toml"\nengine = "monolithic"\n[grid]\n"run.speed_kmh" = [100, 200]\n')
    stability = write(tmp_path, "st.toml", 'base = "s.toml"\nengine = "monolithic"\n[bisect]\nlow = 100\nhigh = 300\n')
    blocker = write(tmp_path, "a_file", "")
    bad = blocker / "out"  # a folder inside a file: impossible for anyone, root included
    args = [a.format(scenario=scenario, sweep=sweep, stability=stability, bad=bad) for a in command]
    assert main(args) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "--out" in err and str(blocker) in err and "unexpected" not in err, err


def test_an_os_error_while_writing_is_a_message_with_exit_2(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    scenario = write(tmp_path, "s.toml", "[run]\nrun_length_m = 25.0\n[guideway]\nn_spans = 3\n")

    def disk_full(path, data) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("orchestrator.files._write_new_file", disk_full)
    assert main(["run", str(scenario), "--engine", "monolithic", "--out", str(tmp_path / "o"), "--quiet"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "No space left on device" in err and "timeseries.csv" in err and "unexpected" not in err


# --- item 4: every file whole, the summary last ---------------------------------------------------
def test_an_interruption_while_writing_leaves_no_summary_and_no_half_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    scenario = write(tmp_path, "s.toml", "[run]\nrun_length_m = 25.0\n[guideway]\nn_spans = 3\n")
    out = tmp_path / "o"

    def ctrl_c(*args, **kwargs) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr("orchestrator.results.figure_png_bytes", ctrl_c)  # after the CSV, before the summary
    assert main(["run", str(scenario), "--engine", "monolithic", "--out", str(out), "--quiet"]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert not (out / "summary.json").exists()  # no "ok" beside incomplete files
    assert not list(out.iterdir())  # nothing of the interrupted writing, no temporary file either


def test_sweep_files_are_readable_by_others_under_umask_022(tmp_path: Path) -> None:
    base = maglev.Scenario("s", run={"run_length_m": 25.0}, guideway={"n_spans": 3, "monitor_span": 1})
    old = os.umask(0o022)
    try:
        maglev.sweep({"run.speed_kmh": [300.0]}, base=base, engine="monolithic", workers=1, out=tmp_path / "sw")
    finally:
        os.umask(old)
    files = [p for p in (tmp_path / "sw").rglob("*") if p.is_file()]
    assert {"sweep.csv", "sweep.json", "summary.json", "scenario.json"} <= {p.name for p in files}
    assert {oct(p.stat().st_mode & 0o777) for p in files} == {oct(0o644)}


# --- item 5: a diverged run, and a DAF that is not defined ----------------------------------------
def test_a_diverged_run_reports_the_gap_closed_not_a_magnet_through_the_rail(tmp_path: Path) -> None:
    scenario = maglev.Scenario(
        "div",
        run={"run_length_m": 100.0, "em_model": "linear"},
        guideway={"n_spans": 5},
        irregularity={"profile": "KIMM03", "scale": 3.0},
    )
    result = maglev.run(scenario, engine="monolithic", progress=False)
    assert result.status == "diverged" and result.divergence.reason == "contact"
    assert result.channels["airgap"].min() < -8e-3  # the last sample is past the contact ...
    summary = result.summary
    assert summary["airgap_dev_min_mm"] == -8.0  # ... the summary says the gap closed (-z0)
    valid = result.channels["voltage"][:-1]
    assert summary["voltage_dev_max_v"] == pytest.approx(float(np.abs(valid).max()))  # the physical samples only


def test_daf_is_null_without_a_deflection_to_divide(tmp_path: Path) -> None:
    scenario = maglev.Scenario("flat", run={"run_length_m": 60.0}, guideway={"n_spans": 3, "monitor_span": 1})
    result = maglev.run(scenario, engine="monolithic", progress=False)
    assert result.summary["daf_deflection"] > 0.9
    result.channels["deflection_mid"][:] = 0.0  # a girder that did not deflect: no DAF (it used to say 0)
    summary = summarize(result)
    assert summary["daf_deflection"] is None and summary["daf_moment"] is None


# --- item 7: export-ssp as strict as run ----------------------------------------------------------
def test_export_ssp_refuses_a_non_fmu_controller_and_a_negative_stop_time(tmp_path: Path, capsys) -> None:
    write(tmp_path, "not_an.fmu", "this is not a zip file")
    scenario = write(
        tmp_path, "s.toml", "[run]\nrun_length_m = 25.0\n[guideway]\nn_spans = 3\n[cosim]\ncontroller_fmu = 'not_an.fmu'\n"
    )
    assert main(["export-ssp", str(scenario), "--out", str(tmp_path / "a.ssp")]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "controller" in err and "not_an.fmu" in err and "not a readable FMU" in err and "unexpected" not in err
    good = write(tmp_path, "g.toml", "[run]\nrun_length_m = 25.0\n[guideway]\nn_spans = 3\n")
    assert main(["export-ssp", str(good), "--stop-time", "-1", "--out", str(tmp_path / "b.ssp")]) == EXIT_BAD_INPUT
    assert "-1.0" in capsys.readouterr().err and not (tmp_path / "b.ssp").exists()


# --- item 9: the smaller things -------------------------------------------------------------------
def test_version(capsys) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0 and capsys.readouterr().out.strip() == f"maglev {maglev.__version__}"


def test_the_default_scenario_is_found_from_any_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    for command in (["run"], ["compare"], ["export-ssp"]):
        path = Path(build_parser().parse_args(command).scenario)
        assert path.is_absolute() and path.is_file() and path == DEFAULT_SCENARIO
    assert Path(build_parser().parse_args(["stability"]).sweep) == DEFAULT_STABILITY_FILE and DEFAULT_STABILITY_FILE.is_file()
    assert maglev.load(DEFAULT_SCENARIO).name == "fig7_kimm02_300kmh"


def test_run_output_has_no_python_none_or_dicts(tmp_path: Path, capsys) -> None:
    scenario = write(
        tmp_path, "s.toml", "[run]\nrun_length_m = 25.0\n[guideway]\nn_spans = 3\n[irregularity]\nprofile = 'none'\n"
    )
    assert main(["run", str(scenario), "--engine", "monolithic", "--out", str(tmp_path / "o"), "--quiet"]) == EXIT_OK
    out = capsys.readouterr().out
    assert "daf_deflection" in out and "n/a" in out  # the vehicle did not cross its span: no DAF
    assert "None" not in out and "{" not in out


def test_the_run_banner_says_what_the_engine_does(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    monkeypatch.setattr(engines, "run", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))  # banner only
    scenario = write(tmp_path, "s.toml", "[run]\nrun_length_m = 25.0\n[guideway]\nn_spans = 3\n")
    main(["run", str(scenario), "--engine", "cosim", "--macro-step", "0.002", "--out", str(tmp_path / "a"), "--quiet"])
    assert "150 macro steps of 2 ms (gauss-seidel)" in capsys.readouterr().err
    main(["run", str(scenario), "--engine", "monolithic-adaptive", "--out", str(tmp_path / "b"), "--quiet"])
    err = capsys.readouterr().err
    assert "DOP853" in err and "sampled every 1 ms" in err and "steps of" not in err
    main(["run", str(scenario), "--engine", "monolithic", "--out", str(tmp_path / "c"), "--quiet"])
    assert "300 RK4 steps of 1 ms" in capsys.readouterr().err


def test_a_folder_given_as_a_scenario_file_is_called_a_folder(tmp_path: Path, capsys) -> None:
    assert main(["run", str(tmp_path), "--engine", "monolithic"]) == EXIT_BAD_INPUT
    assert "is a folder" in capsys.readouterr().err


def test_stability_without_bisect_says_what_it_scans(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    monkeypatch.setattr("orchestrator.sweep.stability.run_stability", lambda *a, **k: [])
    write(tmp_path, "s.toml", "[run]\nrun_length_m = 25.0\n[guideway]\nn_spans = 3\n")
    study = write(tmp_path, "st.toml", 'base = "s.toml"\nengine = "monolithic"\n')
    main(["stability", str(study), "--workers", "1", "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert "run.speed_kmh from 50 to 700 in steps of 100" in err and "has no [bisect]" in err


@pytest.mark.parametrize("workers", ["0", "-2"])
def test_workers_below_one_are_refused(workers: str, capsys) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["sweep", "whatever.toml", "--workers", workers])
    assert stop.value.code == EXIT_BAD_INPUT and "whole number >= 1" in capsys.readouterr().err
    with pytest.raises(maglev.ScenarioError, match="whole number >= 1"):
        maglev.sweep({"run.speed_kmh": [100.0]}, workers=0)


def test_the_reference_curve_of_an_overlay_stays_visible() -> None:
    """The reference (first) run is drawn wide and light under the other, which is thin on top."""
    scenario = maglev.Scenario("o", run={"run_length_m": 10.0}, guideway={"n_spans": 1})
    result = maglev.run(scenario, engine="monolithic", progress=False)
    fig = timeseries_figure([result, result], labels=["reference", "other"])
    for ax in fig.axes:
        reference, other = ax.get_lines()
        assert reference.get_linewidth() >= 2.5 * other.get_linewidth()
        assert reference.get_zorder() < other.get_zorder() and reference.get_alpha() < 1.0


def test_studies_doc_does_not_call_the_scheduler_option_unimplemented() -> None:
    text = (REPO / "docs" / "studies.md").read_text()
    assert "--scheduler" in text and "not implemented" not in text


def test_diverged_exit_code_and_summary_from_the_command_line(tmp_path: Path) -> None:
    scenario = write(
        tmp_path,
        "d.toml",
        "[run]\nrun_length_m = 100.0\n[guideway]\nn_spans = 5\n[irregularity]\nprofile = 'KIMM03'\nscale = 3.0\n",
    )
    out = tmp_path / "div"
    assert main(["run", str(scenario), "--engine", "monolithic", "--em", "linear", "--out", str(out), "--quiet"]) == EXIT_DIVERGED
    assert json.loads((out / "summary.json").read_text())["airgap_dev_min_mm"] == -8.0


# --- issue 21: nothing stale, nothing orphaned, nothing silently wrong -----------------------------
SHORT = "[run]\nrun_length_m = 25.0\n[guideway]\nn_spans = 3\n"


@pytest.fixture
def sigint_raises():
    """SIGINT raises KeyboardInterrupt in this process (as in a terminal), whatever started pytest."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def folder_bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def an_earlier_run(tmp_path: Path) -> tuple[Path, Path, dict[str, bytes]]:
    """A nonlinear run of SHORT into ``tmp_path / "o"``: (scenario file, folder, its files' bytes)."""
    scenario = write(tmp_path, "s.toml", SHORT)
    out = tmp_path / "o"
    assert main(["run", str(scenario), "--engine", "monolithic", "--out", str(out), "--quiet"]) == EXIT_OK
    return scenario, out, folder_bytes(out)


def test_an_interrupted_run_into_an_earlier_runs_folder_leaves_that_run_intact(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    scenario, out, earlier = an_earlier_run(tmp_path)

    def ctrl_c(*args, **kwargs) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr("orchestrator.results.figure_png_bytes", ctrl_c)  # the new CSV is made, then Ctrl-C
    assert main(["run", str(scenario), "--engine", "monolithic", "--em", "linear", "--out", str(out), "--quiet"]) == 130
    assert folder_bytes(out) == earlier  # the nonlinear run, whole: no linear CSV beside its summary
    assert json.loads(earlier["summary.json"])["em_model"] == "nonlinear"


def test_a_run_without_parquet_removes_the_parquet_of_the_run_before(tmp_path: Path, capsys) -> None:
    scenario = write(tmp_path, "s.toml", SHORT)
    out = tmp_path / "o"
    assert main(["run", str(scenario), "--engine", "monolithic", "--out", str(out), "--parquet", "--quiet"]) == EXIT_OK
    assert (out / "timeseries.parquet").is_file()
    assert main(["run", str(scenario), "--engine", "monolithic", "--em", "linear", "--out", str(out), "--quiet"]) == EXIT_OK
    assert {p.name for p in out.iterdir()} == set(RUN_FILES) - {"timeseries.parquet"}


def test_a_ctrl_c_while_the_files_are_renamed_waits_for_the_last_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, sigint_raises, capsys
) -> None:
    scenario = write(tmp_path, "s.toml", SHORT)
    out = tmp_path / "o"
    assert main(["run", str(scenario), "--engine", "monolithic", "--out", str(out), "--quiet"]) == EXIT_OK
    real_replace, renamed = os.replace, []

    def replace_with_a_ctrl_c(source, target) -> None:
        if not renamed:
            os.kill(os.getpid(), signal.SIGINT)  # arrives between the first and the second rename
        renamed.append(Path(target).name)
        real_replace(source, target)

    monkeypatch.setattr(os, "replace", replace_with_a_ctrl_c)
    assert main(["run", str(scenario), "--engine", "monolithic", "--em", "linear", "--out", str(out), "--quiet"]) == 130
    monkeypatch.undo()
    assert set(renamed) == set(RUN_FILES) - {"timeseries.parquet"} and renamed[-1] == "summary.json"  # all, the summary last
    summary = json.loads((out / "summary.json").read_text())
    assert summary["em_model"] == "linear" and summary["status"] == "ok"  # the new run, whole
    rows = np.loadtxt(out / "timeseries.csv", delimiter=",", skiprows=1)
    assert rows[-1, 0] == pytest.approx(summary["sim_time_s"])


SIGTERM_SCRIPT = """
import os, signal, sys, threading
import orchestrator.monolithic as target
original, calls = target._rk4_step, [0]
def patched(*args, **kwargs):
    calls[0] += 1
    if calls[0] == 300:
        threading.Timer(0.0, os.kill, (os.getpid(), signal.SIGTERM)).start()
    return original(*args, **kwargs)
target._rk4_step = patched
from orchestrator.cli import main
sys.exit(main(["run", {scenario!r}, "--engine", "monolithic", "--out", {out!r}, "--quiet"]))
"""


def test_sigterm_stops_a_run_as_ctrl_c_does_with_exit_143(tmp_path: Path) -> None:
    scenario = write(tmp_path, "long.toml", "[run]\nrun_length_m = 300.0\n[guideway]\nn_spans = 13\n")
    out = tmp_path / "out"
    script = SIGTERM_SCRIPT.format(scenario=str(scenario), out=str(out))
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 143, proc.stderr
    assert "interrupted by SIGTERM" in proc.stderr and "Traceback" not in proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    rows = np.loadtxt(out / "timeseries.csv", delimiter=",", skiprows=1)
    assert summary["status"] == "interrupted" and 250 <= len(rows) < 3601  # what was computed, not the whole run


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("[run]\ntime_step_s = 1e-12\n", ["time_step_s = 1e-12", "[1e-06, 0.01]"]),
        ("[run]\nrun_length_m = 1e12\nallow_beyond_guideway = true\n", ["run_length_m = 1000000000000.0", "(0, 100000]"]),
        ("[guideway]\nspan_length_m = 1e300\n", ["span_length_m = 1e+300", "[1, 1000]"]),
        ("[guideway]\nmass_t_per_m = 10.0\nfirst_frequency_hz = 1e300\n", ["first_frequency_hz = 1e+300", "(0, 1000]"]),
        ("[irregularity]\nscale = 1e300\n", ["scale = 1e+300", "[0, 100]"]),
        ("[run]\napproach_m = 1e300\n", ["approach_m = 1e+300", "[0, 1000]"]),
    ],
)
def test_every_value_has_a_range(tmp_path: Path, text: str, words: list[str], no_work, capsys) -> None:
    scenario = write(tmp_path, "s.toml", text)
    assert main(["run", str(scenario), "--engine", "monolithic", "--out", str(tmp_path / "o")]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert all(w in err for w in words) and "unexpected" not in err, err


def test_a_run_that_would_not_fit_in_memory_is_refused_before_it_allocates(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, no_work, capsys
) -> None:
    from orchestrator import results

    monkeypatch.setattr(results, "available_memory_bytes", lambda: 2**30)  # a machine with 1 GiB free
    scenario = write(tmp_path, "s.toml", "[run]\nrun_length_m = 100000.0\ntime_step_s = 1e-5\nallow_beyond_guideway = true\n")
    assert main(["run", str(scenario), "--engine", "monolithic", "--out", str(tmp_path / "o")]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    samples = round(100000.0 / (300 / 3.6) / 1e-5) + 2
    assert f"{samples:.3g} samples" in err and f"{results.bytes_text(samples * results.MEMORY_PER_SAMPLE_B)}" in err
    assert "1 GiB are available" in err and "time_step_s" in err and not (tmp_path / "o").exists()


def test_a_full_disk_names_the_file_and_the_folder_and_says_what_was_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    import errno

    from orchestrator import files

    scenario, out, earlier = an_earlier_run(tmp_path)
    real = files._write_new_file

    def full_at_the_plot(path: Path, data: bytes) -> None:
        if "timeseries.png" in path.name:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(path, data)

    monkeypatch.setattr(files, "_write_new_file", full_at_the_plot)
    assert main(["run", str(scenario), "--engine", "monolithic", "--em", "linear", "--out", str(out)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert f"maglev: error: cannot write timeseries.png in {out}/ (No space left on device)" in err
    assert f"{out}/ holds what it held before" in err and "::" not in err
    assert folder_bytes(out) == earlier  # the earlier run, whole, and no temporary file


def test_an_os_error_without_a_file_name_has_no_double_colon(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    def no_space(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(engines, "run", no_space)
    scenario = write(tmp_path, "s.toml", SHORT)
    assert main(["run", str(scenario), "--engine", "monolithic", "--out", str(tmp_path / "o"), "--quiet"]) == EXIT_BAD_INPUT
    assert capsys.readouterr().err.strip().splitlines()[-1] == "maglev: error: No space left on device"


def test_controller_check_refuses_an_unwritable_json_before_the_check(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    def forbidden(*args, **kwargs):
        raise AssertionError("the check ran before the --json path was checked")

    monkeypatch.setattr("maglev.api.check_controller", forbidden)
    monkeypatch.setattr("maglev.check_controller", forbidden, raising=False)
    blocker = write(tmp_path, "a_file", "")
    assert main(["controller", "check", "any.fmu", "--json", str(blocker / "report.json")]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "--json" in err and str(blocker) in err and "unexpected" not in err, err


def test_sweep_quiet_still_says_where_the_results_are(tmp_path: Path, capsys) -> None:
    write(tmp_path, "s.toml", SHORT)
    sweep = write(tmp_path, "sw.toml", 'base = "s.toml"\nengine = "monolithic"\n[grid]\n"run.speed_kmh" = [200, 300]\n')
    out = tmp_path / "o"
    assert main(["sweep", str(sweep), "--workers", "1", "--out", str(out), "--quiet"]) == EXIT_OK
    assert capsys.readouterr().out.strip() == f"sweep sw: 2 runs (2 ok); results in {out}/ (sweep.csv, runs/)"


def test_a_second_sweep_into_the_same_folder_is_refused(tmp_path: Path, capsys) -> None:
    from orchestrator.sweep import folder_lock

    write(tmp_path, "s.toml", SHORT)
    sweep = write(tmp_path, "sw.toml", 'base = "s.toml"\nengine = "monolithic"\n[grid]\n"run.speed_kmh" = [200, 300]\n')
    stability = write(tmp_path, "st.toml", 'base = "s.toml"\nengine = "monolithic"\n[bisect]\nlow = 100\nhigh = 300\n')
    out = tmp_path / "o"
    with folder_lock(out):  # a sweep of another process writes there
        for command in (["sweep", str(sweep)], ["stability", str(stability)]):
            assert main([*command, "--workers", "1", "--out", str(out), "--quiet"]) == EXIT_BAD_INPUT
            err = capsys.readouterr().err
            assert f"another maglev sweep or stability (process {os.getpid()}) is writing there" in err, err
    assert not (out / "runs").exists() and not (out / "sweep.csv").exists()


def test_stability_quiet_still_says_where_the_results_are(tmp_path: Path, capsys) -> None:
    write(tmp_path, "s.toml", SHORT)
    study = write(
        tmp_path,
        "st.toml",
        'base = "s.toml"\nengine = "monolithic"\n[bisect]\nlow = 200\nhigh = 300\nscan_step = 100\ntolerance = 100\n',
    )
    out = tmp_path / "o"
    assert main(["stability", str(study), "--workers", "1", "--out", str(out), "--quiet"]) == EXIT_OK
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"  results in {out}/ (stability.csv, stability.json, runs/)"


def test_an_interrupted_comparison_leaves_the_earlier_one_whole(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    scenario = maglev.Scenario("c", run={"run_length_m": 10.0}, guideway={"n_spans": 1})
    linear = maglev.run(scenario, engine="monolithic", em_model="linear", progress=False)
    nonlinear = maglev.run(scenario, engine="monolithic", progress=False)
    out = tmp_path / "cmp"
    maglev.compare(linear, nonlinear, labels=("linear", "nonlinear")).save(out)
    earlier = folder_bytes(out)

    def ctrl_c(*args, **kwargs) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr("orchestrator.compare.figure_png_bytes", ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        maglev.compare(nonlinear, linear, labels=("nonlinear", "linear")).save(out)
    assert folder_bytes(out) == earlier
