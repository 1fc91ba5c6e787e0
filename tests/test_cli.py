import gzip
import json
import re
import subprocess
import sys
from pathlib import Path

import libsumo
import numpy as np
import pandas as pd
import pytest
from synthetic import make_trips

from sumo_scaling.core.network import load_network, sumo_binary

SUMMARY_KEYS = {
    "n_trips_read",
    "n_trips_used",
    "dropped",
    "distance_offset",
    "methods",
    "software",
    "timings_s",
}
STAT_KEYS = {"p5_s", "p25_s", "p50_s", "p75_s", "p95_s", "max_s", "exact_share", "rmsle", "n"}


def cli_process(*args, cwd=None):
    """The command line as a user runs it: a new Python process."""
    return subprocess.run(
        [sys.executable, "-m", "sumo_scaling.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
    )


def cli(*args):
    """The command line's ``main`` in this process (no interpreter start-up per call), its
    exit code and output as :func:`cli_process` gives them; an exception that escapes ``main``
    shows as a traceback on stderr."""
    import contextlib
    import io
    import traceback

    from sumo_scaling.cli import main

    out, err = io.StringIO(), io.StringIO()
    argv = [str(a) for a in args]
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's own errors
            code = exc.code if isinstance(exc.code, int) else 2
        except Exception:
            traceback.print_exc()
            code = 1
    return subprocess.CompletedProcess(argv, code, out.getvalue(), err.getvalue())


def _check_outputs(out, methods=("mfm", "ssm", "asm")):
    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert set(summary["timings_s"]) >= {"read", "match", "route", "fit", "write"}
    for m in methods:
        assert (out / f"weights_{m}.xml.gz").is_file()
        assert (out / f"factors_{m}.parquet").is_file()
        assert set(summary["methods"][m]) == {"in_sample", "held_out"}
        assert set(summary["methods"][m]["held_out"]) == STAT_KEYS
    for name in ("trips.parquet", "error_ranges.png", "distances.png"):
        assert (out / name).is_file()
    assert (out / "distances.png").read_bytes()[:4] == b"\x89PNG"
    _check_versions(summary["software"])
    return summary


def _check_versions(software):
    """The recorded SUMO versions are those of the netconvert binary and libsumo that ran."""
    netconvert = subprocess.run(
        [sumo_binary("netconvert"), "--version"], capture_output=True, text=True
    ).stdout.splitlines()[0]
    assert netconvert.endswith(f" {software['eclipse-sumo']}")
    assert libsumo.getVersion()[1] == f"SUMO {software['libsumo']}"
    assert all(software[name] for name in ("numpy", "scipy", "cvxpy", "highspy"))


@pytest.fixture(scope="module")
def midtown_trips(midtown_net, tmp_path_factory):
    net = load_network(midtown_net)
    true = np.where(net.centroid_xy[:, 1] > np.median(net.centroid_xy[:, 1]), 2.5, 1.5)
    trips, _ = make_trips(midtown_net, true, 300, seed=4)
    path = tmp_path_factory.mktemp("midtown_trips") / "trips.csv"
    trips.to_csv(path, index=False)
    return path


def test_calibrate_end_to_end_from_osm(root, midtown_trips, tmp_path):
    osm = tmp_path / "midtown.osm.gz"
    osm.write_bytes(
        (root / "nets/midtown-manhattan/midtown-manhattan-drive_2025-01-25.osm.gz").read_bytes()
    )
    proc = cli_process(
        "calibrate",
        "--net",
        osm,
        "--trips",
        midtown_trips,
        "--folds",
        "3",
        "--quiet",
        "--out",
        tmp_path / "out",
    )
    assert proc.returncode == 0, proc.stderr
    summary = _check_outputs(tmp_path / "out")
    assert summary["n_trips_used"] >= 0.95 * summary["n_trips_read"]
    assert summary["distance_offset"]["within_250m"] > 0.95
    held = {m: summary["methods"][m]["held_out"]["p50_s"] for m in ("mfm", "ssm", "asm")}
    assert held["ssm"] < held["mfm"] and held["asm"] < held["mfm"]
    assert "mfm" in proc.stdout and "held_out" in proc.stdout


@pytest.mark.parametrize(
    "command", [[], ["calibrate"], ["simulate"], ["sumo-config"], ["run"], ["export", "fleetpy"]]
)
def test_every_help_lists_the_options(command):
    proc = cli(*command, "--help")
    assert proc.returncode == 0, proc.stderr
    assert "usage:" in proc.stdout


def test_net_command(root, tmp_path):
    proc = cli(
        "net", root / "nets/west-oakland/west-oakland.osm.gz", "-o", tmp_path / "wo.net.xml.gz"
    )
    assert proc.returncode == 0, proc.stderr
    assert "edges" in proc.stdout and (tmp_path / "wo.net.xml.gz").is_file()


def _assert_clean_error(proc, *words):
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("sumo-scaling: error:"), proc.stderr
    for w in words:
        assert w in lines[0], lines[0]


def test_bad_input_gives_one_line_and_exit_2(midtown_net, midtown_trips, tmp_path):
    out = tmp_path / "o"
    _assert_clean_error(
        cli(
            "calibrate", "--net", midtown_net, "--trips", tmp_path / "nope.csv", "--out", out, "-q"
        ),
        "trip file not found",
        "nope.csv",
    )
    _assert_clean_error(
        cli(
            "calibrate",
            "--net",
            tmp_path / "none.net.xml",
            "--trips",
            midtown_trips,
            "--out",
            out,
            "-q",
        ),
        "network file not found",
    )
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    _assert_clean_error(
        cli("calibrate", "--net", midtown_net, "--trips", empty, "--out", out, "-q"),
        "empty.csv",
        "empty",
    )
    wrong = tmp_path / "wrong.csv"
    wrong.write_text("a,b,c\n1,2,3\n")
    _assert_clean_error(
        cli("calibrate", "--net", midtown_net, "--trips", wrong, "--out", out, "-q"),
        "wrong.csv",
        "missing column",
    )
    _assert_clean_error(
        cli(
            "calibrate",
            "--net",
            midtown_net,
            "--trips",
            midtown_trips,
            "--methods",
            "mfm,xyz",
            "--out",
            out,
            "-q",
        ),
        "--methods values must each be one of mfm, ssm, asm, rsm",
        "xyz",
    )
    plain = tmp_path / "plain.net.xml"
    subprocess.run(
        [sumo_binary("netgenerate"), "--grid", "--grid.number", "3", "-o", str(plain)],
        check=True,
        capture_output=True,
    )
    _assert_clean_error(
        cli("calibrate", "--net", plain, "--trips", midtown_trips, "--out", out, "-q"),
        "no geo-projection",
    )
    _assert_clean_error(
        cli(
            "calibrate",
            "--net",
            midtown_net,
            "--trips",
            midtown_trips,
            "--period-min",
            "7",
            "--out",
            out,
            "-q",
        ),
        "--period-min must divide a day (1440 min)",
    )
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text('[network]\nosm = "x.osm"\n[calibration]\nperiod = 30\n')
    _assert_clean_error(cli("run", bad_toml), "unknown key", "period")
    assert not out.exists()


@pytest.mark.slow
def test_june_burst_scenario(root, tmp_path):
    proc = cli_process(
        "run", root / "scenarios/manhattan-2016-06-09.toml", "--out", tmp_path / "june", "-q"
    )
    assert proc.returncode == 0, proc.stderr
    summary = _check_outputs(tmp_path / "june")
    assert summary["n_trips_read"] == 998
    # the paper's matching figures: 73 % within 250 m, 92.3 % within 1 km
    assert summary["distance_offset"]["within_250m"] >= 0.73
    assert summary["distance_offset"]["within_1km"] >= 0.923
    assert (tmp_path / "june" / "map_ssm.png").is_file()
    ins = summary["methods"]
    assert ins["ssm"]["in_sample"]["p50_s"] < ins["mfm"]["in_sample"]["p50_s"]
    assert ins["asm"]["in_sample"]["exact_share"] > ins["mfm"]["in_sample"]["exact_share"]
    # the [simulate] sweep: fleets x networks, Fig. 5, and the replay check per network
    sim = tmp_path / "june" / "simulation"
    table = pd.read_csv(sim / "sweep.csv")
    assert len(table) == 15 and table.complete.all()
    assert set(table.network) == {"free", "mfm", "ssm", "asm", "rsm"}
    for _, rows in table.groupby("network"):
        rows = rows.sort_values("fleet")
        assert rows.served.iloc[-1] > rows.served.iloc[0]
    free = table[table.network == "free"].served.sum()
    assert all(table[table.network == m].served.sum() < free for m in ("mfm", "ssm", "rsm"))
    assert (sim / "fleet_sweep.png").is_file() and (sim / "mfm_100" / "kpis.json").is_file()
    for report in json.loads((sim / "replay.json").read_text()):
        first, last = report["rounds"][0], report["rounds"][-1]
        med = "simulated_vs_calibrated"
        assert last[med]["median_s"] <= first[med]["median_s"]


@pytest.mark.slow
def test_march_typical_weekday_scenario(root, tmp_path):
    proc = cli_process(
        "run", root / "scenarios/manhattan-2016-03.toml", "--out", tmp_path / "march", "-q"
    )
    assert proc.returncode == 0, proc.stderr
    summary = _check_outputs(tmp_path / "march")
    assert summary["n_trips_read"] == 24422
    assert summary["n_periods"] == 48  # weekdays pooled onto one day of 30-minute periods
    assert summary["dropped"]["outside_pool_days"] > 0
    assert summary["distance_offset"]["within_250m"] >= 0.73
    assert summary["distance_offset"]["within_1km"] >= 0.923
    text = gzip.decompress((tmp_path / "march" / "weights_asm.xml.gz").read_bytes()).decode()
    assert text.count("<interval ") == 48
    assert 'begin="84600.00" end="86400.00"' in text


def test_malformed_key_value_options(midtown_net, midtown_trips, tmp_path):
    for option, value in (("--columns", "pickup_time"), ("--solver", "ssm=")):
        proc = cli(
            "calibrate",
            "--net",
            midtown_net,
            "--trips",
            midtown_trips,
            option,
            value,
            "--out",
            tmp_path / "o",
            "-q",
        )
        _assert_clean_error(proc, option, "expects")


@pytest.mark.slow
def test_bad_rsm_parameters(midtown_net, midtown_trips, tmp_path):
    proc = cli(
        "calibrate",
        "--net",
        midtown_net,
        "--trips",
        midtown_trips,
        "--methods",
        "rsm",
        "--rsm-strength",
        "-1",
        "--out",
        tmp_path / "o",
        "-q",
    )
    _assert_clean_error(proc, "--rsm-strength must be non-negative, got -1")
    bad = tmp_path / "bad_rsm.toml"
    cases = (
        ("rsm_inner_folds = 1", "[calibration] rsm_inner_folds must be at least 2, got 1"),
        ("rsm_stop_errors = 0", "rsm_stop_errors must be positive, got 0.0"),
        ('rsm_kappa = "high"', "rsm_kappa must be a number, got 'high'"),
        ("rsm_huber_grid_s = [120, -1]", "rsm_huber_grid_s values must each be positive"),
        ('rsm_huber_grid_s = ["wide"]', "rsm_huber_grid_s values must each be a number"),
        ("rsm_huber_s = 0", "rsm_huber_s must be positive, got 0.0"),
        ("rsm_window_periods = 0", "rsm_window_periods must be at least 1"),
        ("rsm_smoothings = [0, -10]", "rsm_smoothings values must each be non-negative"),
        ("rsm_smoothing = -1", "rsm_smoothing must be non-negative, got -1.0"),
        ("rsm_smoothings = []", "rsm_smoothings must hold at least one value, got []"),
        ("rsm_window_periods = 2.5", "rsm_window_periods must be a whole number, got 2.5"),
        ("folds = 2.5", "folds must be a whole number, got 2.5"),
        ("jobs = -2", "[calibration] jobs must be 0 or more, got -2"),
        ('cell_m = "wide"', "[calibration] cell_m must be a number, got 'wide'"),
        ("[filter]\nmin_speed_mph = -1", "[filter] min_speed_mph must be non-negative, got -1.0"),
    )
    for line, message in cases:
        bad.write_text(
            f'[network]\nnet = "x.net.xml"\n[trips]\nfiles = ["t.csv"]\n[calibration]\n{line}\n'
        )
        _assert_clean_error(cli("run", bad), str(bad), message)


def test_bad_simulate_options(midtown_net, midtown_trips, tmp_path):
    base = ["simulate", "--net", midtown_net, "--trips", midtown_trips, "--out", tmp_path / "s"]
    other = tmp_path / "other_network.xml"
    other.write_text(
        '<meandata><interval id="x" begin="0" end="1800"><edge id="elsewhere" traveltime="9"/>'
        "</interval></meandata>\n"
    )
    cases = (
        (["--fleet", "5", "--weights", other], ("other_network.xml", "another network")),
        (["--fleet", "0"], ("fleet",)),
        (["--fleet", "10000000"], ("fleet must fit on the network", "room for")),
        (["--fleet", "5", "--begin", "25:99"], ("--begin", "HH:MM")),
        (["--fleet", "5", "--begin", "10:00", "--end", "09:00"], ("begin", "end")),
        (["--fleet", "5", "--speed-correction", "fast"], ("--speed-correction",)),
        (["--fleet", "5", "--demand-scale", "-2"], ("--demand-scale must be positive",)),
        (["--fleet", "5", "--batch-s", "0.5"], ("--batch-s must be at least 1, got 0.5",)),
        (["--fleet", "5", "--max-wait-s", "soon"], ("--max-wait-s expects a number",)),
        (["--fleet", "5", "--signals", "green"], ("--signals must be one of actuated",)),
        (["--fleet", "5", "--weights", tmp_path / "none.xml"], ("weight file",)),
    )
    for extra, words in cases:
        _assert_clean_error(cli(*base, *extra, "-q"), *words)


def test_bad_simulate_section(tmp_path):
    head = (
        '[network]\nnet = "x.net.xml"\n[trips]\nfiles = ["t.csv"]\n'
        '[calibration]\nmethods = ["mfm"]\n'
    )
    cases = (
        ("fleets = [0]", "fleets"),
        ('networks = ["ssm"]', "not calibrated"),
        ("demand_scale = -1", "demand_scale"),
        ('begin = "noon"', "HH:MM"),
        ("colour = 3", "unknown key"),
    )
    for line, word in cases:
        bad = tmp_path / "bad_sim.toml"
        bad.write_text(head + "[simulate]\n" + line + "\n")
        _assert_clean_error(cli("run", bad), word)


def test_progress_in_a_log_is_a_plain_line_now_and_then(monkeypatch, capsys):
    from sumo_scaling.core import progress

    monkeypatch.setattr(progress, "LOG_EVERY_S", 0.0)
    with progress.progress_bar(True, "route", " origins", 3) as bar:  # stderr: not a terminal
        bar.update()
        bar.update(2)
    assert capsys.readouterr().err == "route: 1/3 origins\nroute: 3/3 origins\n"
    monkeypatch.setattr(progress, "LOG_EVERY_S", 3600.0)
    with progress.progress_bar(True, "fit", " fits") as bar:
        bar.update(5)
    assert capsys.readouterr().err == ""


def test_error_stands_on_its_own_line_after_progress_bars(midtown_net, tmp_path):
    header_only = tmp_path / "header.csv"
    header_only.write_text(
        "tpep_pickup_datetime,tpep_dropoff_datetime,trip_distance,pickup_longitude,"
        "pickup_latitude,dropoff_longitude,dropoff_latitude\n"
    )
    proc = cli_process(
        "calibrate", "--net", midtown_net, "--trips", header_only, "--out", tmp_path / "o"
    )
    assert proc.returncode == 2
    last = proc.stderr.split("\n")[-2]  # the text ends with a newline
    assert last == f"sumo-scaling: error: {header_only} holds no trip rows", proc.stderr
    assert proc.stderr.endswith(last + "\n")


def test_every_subcommand_takes_q():
    import argparse

    from sumo_scaling.cli import build_parser

    def leaves(parser):
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            yield parser
        for sub in subs:
            for child in sub.choices.values():
                yield from leaves(child)

    progs = [p.prog for p in leaves(build_parser()) if "-q" not in p._option_string_actions]
    assert progs == []


def _same_files(a, b, skip=("summary.json", "timing.json", "kpis.json")):
    """Every file of ``a`` has the bytes of ``b``'s; the skipped ones (they hold wall times)
    are compared without their timing fields, SUMO's own logs (``.sumo/``) not at all."""

    def files(d):
        return sorted(
            p.relative_to(d) for p in d.rglob("*") if p.is_file() and ".sumo" not in p.parts
        )

    names = files(a)
    assert names == files(b)
    for name in names:
        if name.name in skip:
            left, right = (json.loads((d / name).read_text()) for d in (a, b))
            for d in (left, right):
                for key in ("timings_s", "wall_s", "real_time_factor", "software", "timing"):
                    d.pop(key, None)
            assert left == right, name
        elif name.name == "tripinfo.xml":  # SUMO's header comment says when it ran
            left, right = (
                re.sub(r"<!--.*?-->", "", (d / name).read_text(), count=1, flags=re.S)
                for d in (a, b)
            )
            assert left == right
        else:
            assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_save_config_is_a_scenario_that_reruns_the_command(midtown_net, midtown_trips, tmp_path):
    saved = tmp_path / "cal.toml"
    out = tmp_path / "cal"
    argv = ["calibrate", "--net", midtown_net, "--trips", midtown_trips, "--out", out, "-q"]
    argv += ["--methods", "mfm,ssm", "--folds", "2", "--rsm-kappa", "0.2", "--no-plots"]
    assert cli(*argv, "--save-config", saved).returncode == 0
    text = saved.read_text()
    assert "rsm_kappa = 0.2" in text and 'methods = ["mfm", "ssm"]' in text
    assert "plots = false" in text and "[simulate]" not in text
    again = tmp_path / "again"
    proc = cli("run", saved, "--out", again, "-q")
    assert proc.returncode == 0, proc.stderr
    _same_files(out, again)

    fleet_saved = tmp_path / "fleet.toml"
    fleet = tmp_path / "fleet"
    argv = ["simulate", "--net", midtown_net, "--trips", midtown_trips, "--fleet", "20"]
    argv += ["--weights", out / "weights_ssm.xml.gz", "--speed-correction", "1.2"]
    argv += ["--batch-s", "20", "--out", fleet, "-q", "--save-config", fleet_saved]
    assert cli(*argv).returncode == 0
    text = fleet_saved.read_text()
    assert "methods = []" in text and "batch_s = 20.0" in text and "fleets = [20]" in text
    again = tmp_path / "fleet_again"
    proc = cli("run", fleet_saved, "--out", again, "-q")
    assert proc.returncode == 0, proc.stderr
    _same_files(fleet, again)


def test_warnings_go_through_one_logger_as_one_line_each(monkeypatch, capsys):
    import logging
    import warnings

    from sumo_scaling.core import log

    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)
    monkeypatch.setattr(log.LOGGER, "handlers", [])
    monkeypatch.setattr(log.LOGGER, "propagate", True)
    log.log_to_stderr()
    log.warn("rsm failed on the period beginning 0 s")
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = log._show_warning
        warnings.warn("a library's warning", UserWarning, stacklevel=1)
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == "sumo-scaling: warning: rsm failed on the period beginning 0 s"
    assert lines[1].startswith("sumo-scaling: warning: a library's warning (UserWarning in ")
    assert len(lines) == 2 and log.LOGGER.level == logging.WARNING


def test_every_shipped_scenario_loads(root):
    from sumo_scaling.scenario import load_scenario

    paths = sorted((root / "scenarios").glob("*.toml"))
    assert len(paths) >= 4
    for path in paths:
        sc = load_scenario(path)
        assert sc.trip_files and all(Path(f).is_file() for f in sc.trip_files), path
