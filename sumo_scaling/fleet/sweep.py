"""Fleet-size sweep over networks (free flow and each calibrated method), the paper's Fig. 5."""

from __future__ import annotations

import dataclasses
import json
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import pandas as pd
import scipy.sparse as sp

from ..core.executor import Executor
from ..core.files import write_atomic, write_table, write_text_atomic
from ..core.network import Network
from ..core.progress import progress_bar
from ..core.weights import TravelTimes
from .config import SimulationConfig
from .operator import FleetController
from .plots import plot_fleet_sweep
from .simulation import simulate
from .tuning import TuningOptions, tune_window


def tuned_driving(
    network: Network,
    requests: pd.DataFrame,
    traveltimes: TravelTimes,
    config: SimulationConfig,
    options: TuningOptions = TuningOptions(),
) -> tuple[TravelTimes, dict]:
    """Drive times tuned with SUMO in the loop on the requests of the simulated window
    (:func:`.tuning.tune_window`), and the tuning's report."""
    tuning = tune_window(network, requests, traveltimes, config, options)
    return tuning.driving, tuning.report()


def replay_margin_s(report: dict) -> float:
    """The 95th percentile of how far a tuning's replayed trips come from their calibrated times
    (its report's last round): the first pickup margin of runs on those speeds."""
    return float(report["rounds"][-1]["simulated_vs_calibrated"]["p95_s"])


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: a network's edge times, the config (fleet size, ...) and, if tuned,
    the times its edges are driven in."""

    traveltimes: TravelTimes
    config: SimulationConfig
    driving: TravelTimes | None = None

    @property
    def name(self) -> str:
        return f"{self.traveltimes.name}_{self.config.fleet}"


@dataclass(frozen=True)
class SweepInputs:
    """What every run of a sweep shares (sent to each Dask worker once), with the network file's
    bytes for a worker that does not see the file."""

    network: Network
    requests: pd.DataFrame
    route_matrix: sp.csr_matrix
    network_file: bytes = b""

    def local_network(self, work: Path) -> Network:
        if self.network.path.is_file() or not self.network_file:
            return self.network
        path = work / self.network.path.name
        path.write_bytes(self.network_file)
        return dataclasses.replace(self.network, path=path)


def _tune(tt: TravelTimes, base: SimulationConfig, inputs: SweepInputs) -> tuple:
    with tempfile.TemporaryDirectory(prefix="sumo-scaling-net-") as work:
        net = inputs.local_network(Path(work))
        return tuned_driving(net, inputs.requests, tt, base)


def _simulate_run(run: SweepRun, inputs: SweepInputs, network: Network, out: Path, progress=False):
    """One run's simulation on ``network``, its files written into ``out``."""
    return simulate(
        network,
        inputs.requests,
        inputs.route_matrix,
        run.config,
        run.traveltimes,
        out,
        progress=progress,
        driving=run.driving,
    )


def _simulate_files(run: SweepRun, inputs: SweepInputs) -> tuple[dict, dict[str, bytes]]:
    """A run's KPIs and the name and bytes of every file it writes (for a worker without the
    caller's disk)."""
    with tempfile.TemporaryDirectory(prefix="sumo-scaling-run-") as work:
        net = inputs.local_network(Path(work))
        res = _simulate_run(run, inputs, net, Path(work) / "out")
        return res.kpis, {path.name: path.read_bytes() for path in res.written.values()}


def _simulate_into(run: SweepRun, inputs: SweepInputs, out: Path, progress: bool) -> dict:
    """A run's KPIs, its files written into its directory under ``out``."""
    return _simulate_run(run, inputs, inputs.network, out / run.name, progress).kpis


def run_sweep(
    network: Network,
    requests: pd.DataFrame,
    route_matrix: sp.csr_matrix,
    base: SimulationConfig,
    fleets: Sequence[int],
    traveltimes: Sequence[TravelTimes],
    out_dir: str | Path,
    tune_speeds: bool = True,
    progress: bool = False,
    cluster: str = "",
    jobs: int = 1,
) -> pd.DataFrame:
    """Simulate every fleet size on every network; writes ``sweep.csv``, ``sweep.parquet``,
    ``fleet_sweep.png``, ``replay.json`` and one directory of results per run.

    With ``tune_speeds`` each network's driving speeds are tuned first (:func:`tuned_driving`;
    otherwise edges are driven at their times over ``base.speed_correction``). The tunings and
    then the runs are independent tasks, one SUMO process each (libsumo runs one simulation per
    process): in ``jobs`` local processes (0: one per core; 1: this process, with a progress
    bar per run), or with ``cluster`` (see :func:`sumo_scaling.core.cluster.connect`) on Dask
    workers (with ``--nthreads 1``), whose files come back to ``out_dir``.
    """
    FleetController(network, base.operator, base.cell_m).check_fleet_fits(max(fleets), base.meso)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    replays, driving = [], {tt.name: None for tt in traveltimes}
    margin = {tt.name: base.first_margin_s for tt in traveltimes}
    with Executor.open(cluster, jobs, progress) as executor:
        inputs = SweepInputs(network, requests, route_matrix)
        if executor.on_cluster:
            inputs = replace(inputs, network_file=Path(network.path).read_bytes())
        if tune_speeds:
            shared = {"base": base, "inputs": inputs}
            tuned = executor.map(_tune, list(traveltimes), shared)
            for tt, (drive, report) in zip(traveltimes, tuned):
                driving[tt.name], margin[tt.name] = drive, replay_margin_s(report)
                replays.append(report)
        runs = [
            SweepRun(
                tt,
                replace(base, fleet=int(fleet), first_margin_s=margin[tt.name]),
                driving[tt.name],
            )
            for tt in traveltimes
            for fleet in fleets
        ]
        if not executor.on_cluster:
            alone = executor.workers == 1  # one run at a time: each shows its own progress
            here = {"inputs": inputs, "out": out, "progress": progress and alone}
            with progress_bar(progress and not alone, "fleet runs", " runs", len(runs)) as bar:
                kpis = []
                for k in executor.map(_simulate_into, runs, here):
                    kpis.append(k)
                    bar.update(1)
        else:
            kpis = []
            for run, (k, files) in zip(
                runs, executor.map(_simulate_files, runs, {"inputs": inputs})
            ):
                for name, data in files.items():
                    write_atomic(
                        out / run.name / name, lambda tmp, data=data: tmp.write_bytes(data)
                    )
                kpis.append(k)
    table = pd.DataFrame([_row(run, k) for run, k in zip(runs, kpis)])
    write_text_atomic(out / "sweep.csv", table.to_csv(index=False))
    write_table(out / "sweep.parquet", table)
    if replays:
        write_text_atomic(out / "replay.json", json.dumps(replays, indent=2) + "\n")
    plot_fleet_sweep(table, out / "fleet_sweep.png")
    return table


def _row(run: SweepRun, k: dict) -> dict:
    """The sweep table's row of one run."""
    return {
        "network": run.traveltimes.name,
        "fleet": run.config.fleet,
        "mode": k["mode"],
        "complete": k["complete"],
        "requests": k["requests"],
        "served": k["served"],
        "served_share": k["served_share"],
        "profit_usd": k["profit_usd"],
        "wait_mean_s": k["waiting_s"]["mean"],
        "wait_median_s": k["waiting_s"]["median"],
        "wait_p90_s": k["waiting_s"]["p90"],
        "km_driven": k["km"]["driven"],
        "km_occupied": k["km"]["occupied"],
        "km_repositioning": k["km"]["repositioning"],
        "utilisation": k["utilisation"],
        "driving": "tuned" if run.driving is not None else f"x{run.config.speed_correction:g}",
        "teleports": k["teleports"],
        "libsumo_errors": k["libsumo_errors"],
    }
