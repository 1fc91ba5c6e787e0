"""The AMoD fleet simulation in real libsumo on the midtown network with the shipped June trips."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from synthetic import geo_grid

from sumo_scaling.core.network import load_network
from sumo_scaling.core.weights import TravelTimes, write_weight_file
from sumo_scaling.fleet.config import OperatorParams, SimulationConfig
from sumo_scaling.fleet.operator import FleetController
from sumo_scaling.fleet.rebalancer import PHANTOM
from sumo_scaling.fleet.replay import replay, replay_table
from sumo_scaling.fleet.requests import build_requests
from sumo_scaling.fleet.simulation import simulate

BEGIN, END = 21 * 3600, 21 * 3600 + 1200


@pytest.fixture(scope="module")
def setup(midtown_net, root):
    net = load_network(midtown_net)
    trips = root / "scenarios" / "data" / "yellow_tripdata_2016-06-09_2105.csv"
    requests, routes, _ = build_requests(net, trips, BEGIN, END, demand_scale=2.0, seed=3)
    return net, requests, routes


def _uniform(net, factor: float, tmp_path) -> TravelTimes:
    path = write_weight_file(
        tmp_path / f"weights_x{factor}.xml",
        f"x{factor}",
        net.edge_id,
        np.array([0.0]),
        86400.0,
        factor * net.free_flow_time_s[None, :],
    )
    return TravelTimes.from_weight_file(path, net)


def _run(setup, tmp_path, name="run", **kw):
    net, requests, routes = setup
    tt = kw.pop("traveltimes", None)
    config = SimulationConfig(fleet=kw.pop("fleet", 25), begin_s=BEGIN, end_s=END, **kw)
    return simulate(net, requests, routes, config, tt, tmp_path / name)


def _tripinfo(path):
    taxis, rides = {}, []
    for _, el in ET.iterparse(path):
        if el.tag == "tripinfo" and el.find("taxi") is not None:
            taxis[el.get("id")] = (
                float(el.get("routeLength")),
                float(el.find("taxi").get("occupiedDistance")),
            )
        if el.tag == "personinfo":
            r = el.find("ride")
            rides.append(
                (
                    el.get("id"),
                    r.get("vehicle"),
                    float(r.get("waitingTime")),
                    float(r.get("depart")),
                    float(r.get("arrival")),
                    float(r.get("routeLength")),
                )
            )
    return taxis, rides


@pytest.mark.parametrize("meso", [True, False], ids=["meso", "micro"])
def test_fleet_obeys_operator_rules_in_sumo_tripinfo(setup, tmp_path, meso):
    res = _run(setup, tmp_path, meso=meso)
    k = res.kpis
    # enough served rides to check the rules on (micro on 25 mph streets serves fewer)
    assert k["complete"] and k["served"] >= 10 and k["rejected"] > 0
    taxis, rides = _tripinfo(res.written["tripinfo"])
    served = [r for r in rides if not r[0].startswith(PHANTOM) and r[3] >= 0 and r[4] >= 0]
    assert len(served) == k["served"]
    # picked up within ΔT_max of the request time, by SUMO's own clock
    assert max(r[2] for r in served) <= OperatorParams().max_wait_s
    # no taxi carries two customers at once
    by_taxi: dict[str, list] = {}
    for r in rides:
        if r[3] >= 0:
            by_taxi.setdefault(r[1], []).append((r[3], r[4] if r[4] >= 0 else np.inf))
    for legs in by_taxi.values():
        legs.sort()
        assert all(b[0] >= a[1] for a, b in zip(legs, legs[1:]))
    # profit is the paper's formula on SUMO's distances: 0.5 $ per customer, 0.5 $/km with a
    # customer, -0.25 $/km driven, -25 $ per vehicle and day
    driven_km = sum(v[0] for v in taxis.values()) / 1000
    occupied = sum(v[1] for v in taxis.values())
    occupied -= sum(r[5] for r in rides if r[0].startswith(PHANTOM) and r[5] > 0)
    days = (END - BEGIN) / 86400
    expected = 0.5 * len(served) + 0.5 * occupied / 1000 - 0.25 * driven_km - 25 * 25 * days
    assert k["profit_usd"] == pytest.approx(expected, abs=1e-3)
    assert json.loads(res.written["kpis"].read_text())["profit_usd"] == k["profit_usd"]


@pytest.mark.parametrize("meso", [True, False], ids=["meso", "micro"])
def test_rebalancing_moves_idle_taxis(setup, tmp_path, meso):
    op = OperatorParams(rebalance_s=300.0)
    res = _run(setup, tmp_path, f"rebalance{meso}", meso=meso, operator=op, fleet=40)
    k = res.kpis
    assert k["complete"] and k["rebalancing_moves"] > 0 and k["km"]["repositioning"] > 0
    if meso:  # a placeholder ride within one meso segment would take its taxi off the network
        assert k["libsumo_errors"] == 0
    # a taxi that left the network is never given a request again
    assert not any("is not known" in m for m in k["libsumo_error_messages"])
    # placeholder rides are not customers
    assert k["served"] == int((res.requests.status == "served").sum())
    assert res.vehicles.repositioning_m.sum() == pytest.approx(
        1000 * k["km"]["repositioning"], abs=1
    )


def test_run_from_midnight_serves_like_the_same_run_later(setup, tmp_path):
    # in meso a taxi whose first stop is on its insertion edge at time 0 must still leave it
    net, requests, routes = setup
    later = _run(setup, tmp_path, "later", meso=True, fleet=60).kpis
    shifted = requests.assign(request_time_s=requests.request_time_s - BEGIN)
    config = SimulationConfig(fleet=60, begin_s=0, end_s=END - BEGIN, meso=True)
    midnight = simulate(net, shifted, routes, config, out_dir=tmp_path / "midnight")
    assert midnight.kpis["served"] >= 0.9 * later["served"]
    sent = midnight.requests.vehicle[midnight.requests.vehicle != ""].unique()
    assert (midnight.vehicles.set_index("vehicle").driven_m[sent] > 0).all()


def test_slower_network_serves_fewer_requests(setup, tmp_path):
    net = setup[0]
    # a fleet that is not saturated on free flow, so that served requests reflect driving times
    free = _run(setup, tmp_path, "free", meso=True, fleet=60)
    slow = _run(
        setup, tmp_path, "slow", meso=True, fleet=60, traveltimes=_uniform(net, 2.5, tmp_path)
    )
    assert slow.kpis["served"] < free.kpis["served"]
    # and the taxis drive the slower times: seconds per metre with the customer aboard

    def pace(res):
        r = res.requests.dropna(subset=["pickup_s", "dropoff_s", "ride_m"])
        r = r[r.ride_m > 200]
        return float(np.median((r.dropoff_s - r.pickup_s) / r.ride_m))

    assert pace(slow) > 2.0 * pace(free)


def test_same_seed_same_kpis(setup, tmp_path):
    a = _run(setup, tmp_path, "a", meso=True)
    b = _run(setup, tmp_path, "b", meso=True)
    assert a.written["kpis"].read_bytes() == b.written["kpis"].read_bytes()
    assert a.written["requests"].read_bytes() == b.written["requests"].read_bytes()


def test_replay_reproduces_a_uniform_factor(setup, tmp_path):
    net, requests, _ = setup
    tt = _uniform(net, 1.6, tmp_path)
    config = SimulationConfig(fleet=1, begin_s=BEGIN, end_s=END, meso=True)
    trips = replay(net, requests, tt, config)
    free = replay(net, requests, TravelTimes.free_flow(net), config)
    table = replay_table(trips)
    assert table["arrived"] == table["trips"] > 50
    # simulated times follow the factor: 1.6 x the free-flow simulation, and close to the
    # calibrated path times
    ratio = trips.simulated_s.sum() / free.simulated_s.sum()
    assert ratio == pytest.approx(1.6, rel=0.1)
    # driving each edge in half its time halves the trips' driving
    fast = replay(net, requests, tt, config, drive_s=0.5 * tt.traveltime_s[0])
    assert fast.simulated_s.sum() < 0.6 * trips.simulated_s.sum()


def test_controller_takes_the_nearer_vehicle_and_respects_the_deadline(setup):
    net = setup[0]
    ctl = FleetController(net)
    served = np.flatnonzero(ctl.served_edge)
    origin = served[:1]
    near = origin.copy()
    far = served[np.argmax(np.hypot(*(net.centroid_xy[served] - net.centroid_xy[origin]).T))]
    edges = np.array([far, near[0]])
    pos = np.zeros(2)
    a = ctl.assign(
        origin, np.array([5.0]), np.array([2000.0]), np.array([360.0]), edges, pos, np.zeros(2)
    )
    assert list(a.vehicle) == [1]
    none = ctl.assign(
        origin, np.array([5.0]), np.array([2000.0]), np.array([-1.0]), edges, pos, np.zeros(2)
    )
    assert len(none.vehicle) == 0


def _two_zones(net, path):
    """West and east halves of the network's area, as a GeoJSON FeatureCollection."""
    lon, lat = net.xy_to_lonlat(*net.centroid_xy.T)
    s = np.sort(lon)
    mid = float(s[len(s) // 2 - 1] + s[len(s) // 2]) / 2  # between two edges' centres
    lo, hi, la, lb = lon.min() - 0.01, lon.max() + 0.01, lat.min() - 0.01, lat.max() + 0.01

    def box(x0, x1):
        ring = [[x0, la], [x1, la], [x1, lb], [x0, lb], [x0, la]]
        return {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]}}

    doc = {"type": "FeatureCollection", "features": [box(lo, mid), box(mid, hi)]}
    path.write_text(json.dumps(doc))
    return path, lon < mid


def test_rebalancing_over_zone_polygons(setup, tmp_path):
    from sumo_scaling.core.geojson import load_zones

    net = setup[0]
    path, west = _two_zones(net, tmp_path / "zones.geojson")
    ctl = FleetController(net, zones=load_zones(path))
    assert set(np.unique(ctl.region_of_edge)) == {0, 1}
    assert (ctl.region_of_edge == np.where(west, 0, 1)).all()
    # ten idle taxis all in the west: five stay, five go to the east zone's target
    idle = np.flatnonzero(ctl.wait_edge & west)[:10]
    movers, targets = ctl.rebalance(idle)
    assert len(movers) == 5 and (targets == ctl.region_target[1]).all()
    assert not west[ctl.region_target[1]]
    res = _run(
        setup,
        tmp_path,
        "zones",
        meso=True,
        fleet=40,
        zones=str(path),
        operator=OperatorParams(rebalance_s=300.0),
    )
    assert res.kpis["complete"] and res.kpis["rebalancing_moves"] > 0


@pytest.mark.parametrize(
    "text, message",
    [
        ('{"type": "FeatureCollection", "features": []}', "zones.geojson holds no Polygon"),
        ("[]", "zones.geojson: malformed GeoJSON polygon"),
        ('{"type": "Polygon"}', r"malformed GeoJSON polygon \(missing 'coordinates'\)"),
        ('{"type": "Polygon", "coordinates": [[[1, 2], [3]]]}', "malformed GeoJSON polygon"),
        ('{"type": "Polygon", "coordinates": [[1, 2, 3]]}', "a ring must be a list of"),
        ("{not json", "zones.geojson is not valid GeoJSON"),
    ],
)
def test_bad_zones_file_is_one_line_error(tmp_path, text, message):
    from sumo_scaling.core.errors import InputError

    bad = tmp_path / "zones.geojson"
    bad.write_text(text)
    with pytest.raises(InputError, match=message):
        SimulationConfig(zones=str(bad)).validated()


def test_bad_fleet_is_one_line_error(midtown_net, root, tmp_path, capsys):
    from sumo_scaling.cli import main

    trips = root / "scenarios" / "data" / "yellow_tripdata_2016-06-09_2105.csv"
    code = main(
        [
            "simulate",
            "--net",
            str(midtown_net),
            "--trips",
            str(trips),
            "--fleet",
            "0",
            "--out",
            str(tmp_path / "x"),
            "-q",
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "fleet" in err[0]


def test_taxis_are_placed_within_each_edges_room():
    from sumo_scaling.fleet.sumo import _draw_start_edges

    edges, weight = np.arange(10, 20), np.r_[100.0, np.ones(9)]
    room = np.full(10, 3)
    drawn = _draw_start_edges(np.random.default_rng(1), edges, weight, room, 30)
    assert (np.bincount(drawn - 10, minlength=10) == 3).all()  # the heavy edge's overflow moved
    ample = _draw_start_edges(np.random.default_rng(1), edges, weight, np.full(10, 99), 30)
    plain = edges[np.random.default_rng(1).choice(10, size=30, p=weight / weight.sum())]
    assert (ample == plain).all()


def test_a_customer_sumo_removes_with_its_taxi_is_never_read_again(grid_net, tmp_path):
    """SUMO removes a taxi (at a jam teleport beyond its route's end) with its customer but
    keeps the customer's reservation among the assigned ones, whose persons libsumo then reads
    freed: ``std::bad_alloc`` in a busy run. The fleet asks SUMO for open reservations only, and
    tells a taxi's open persons by the persons SUMO still has."""
    import libsumo

    from sumo_scaling.fleet.sumo import ErrorLog, SumoTaxis

    net = load_network(grid_net)
    vtypes = tmp_path / "taxi.add.xml"
    vtypes.write_text(
        '<additional><vType id="taxi" vClass="passenger" personCapacity="1">'
        '<param key="has.taxi.device" value="true"/></vType></additional>'
    )
    libsumo.start(
        [
            "sumo",
            "-n",
            str(grid_net),
            "-a",
            str(vtypes),
            "--no-step-log",
            "--no-warnings",
            "--device.taxi.dispatch-algorithm",
            "traci",
        ]  # fmt: skip
    )
    try:
        sumo = SumoTaxis(net, ErrorLog())
        edges = net.edge_id[np.flatnonzero(net.length_m > 150)]
        libsumo.route.add("r", [edges[0]])
        libsumo.vehicle.add("taxi", "r", typeID="taxi", depart="now", line="taxi")
        libsumo.simulationStep(1)
        assert sumo.add_rider("p0", int(net.index([edges[0]])[0]), 120.0, 1.0, 20, 50.0)
        libsumo.simulationStep(2)
        assert set(sumo.reservations()) == {"p0"}
        assert sumo.dispatch("taxi", "p0", "dispatch p0")
        t = 2.0
        while not sumo.riding("p0") and t < 300:
            t += 1.0
            libsumo.simulationStep(t)
        assert sumo.riding("p0") and sumo.reservations() == {}  # assigned: not open
        libsumo.vehicle.remove("taxi")  # as SUMO removes a taxi teleported past its route
        libsumo.simulationStep(t + 1.0)
        assert "p0" not in sumo.persons()
        for k in range(20):  # new persons, whose memory may reuse the removed one's
            sumo.add_rider(f"q{k}", int(net.index([edges[k % 5]])[0]), 10.0, t + 1.0, 20, 50.0)
        libsumo.simulationStep(t + 2.0)
        assert set(sumo.reservations()) == {f"q{k}" for k in range(20)}
        assert sumo.persons() == {f"q{k}" for k in range(20)}
    finally:
        libsumo.close()


def test_a_request_a_hair_before_a_batch_waits_for_the_next_one(setup, tmp_path):
    """A request time a float's rounding below a batch's (such as 08:59:59.9999999) departs in
    SUMO's next step, after that batch: it goes to the next batch instead of being lost."""
    net, requests, routes = setup
    config = SimulationConfig(fleet=25, begin_s=BEGIN, end_s=END)
    base = simulate(net, requests, routes, config, None, tmp_path / "base").requests
    k = int(np.flatnonzero(base.status.to_numpy() != "unroutable")[0])
    early = requests.copy()
    early.iloc[: k + 1, early.columns.get_loc("request_time_s")] = BEGIN + 60 - 1e-9
    res = simulate(net, early, routes, config, None, tmp_path / "hair")
    assert res.kpis["lost_in_sumo"] == 0
    assert res.requests.status.iat[k] in ("served", "rejected", "late", "on_board_at_end")


def test_interrupted_run_is_marked_incomplete(setup, tmp_path, monkeypatch):
    import libsumo

    calls = {"n": 0}
    real_step = libsumo.simulationStep

    def step(t=0.0):
        calls["n"] += 1
        if calls["n"] == 300:
            raise KeyboardInterrupt
        return real_step(t)

    monkeypatch.setattr(libsumo, "simulationStep", step)
    res = _run(setup, tmp_path, "cut", meso=True)
    kpis = json.loads(res.written["kpis"].read_text())
    assert kpis["complete"] is False and kpis["failure"] == "interrupted"
    assert kpis["simulated_s"] < END - BEGIN


def test_a_run_sumo_ends_is_counted_reported_and_exits_non_zero(
    midtown_net, root, tmp_path, monkeypatch, capsys
):
    import libsumo

    from sumo_scaling.cli import EXIT_INCOMPLETE, main

    real_step, calls = libsumo.simulationStep, {"n": 0}

    def step(t=0.0):
        calls["n"] += 1
        if calls["n"] == 200:
            raise libsumo.TraCIException("Person 'p7' is not known")
        return real_step(t)

    monkeypatch.setattr(libsumo, "simulationStep", step)
    trips = root / "scenarios" / "data" / "yellow_tripdata_2016-06-09_2105.csv"
    out = tmp_path / "ended"
    argv = ["simulate", "--net", str(midtown_net), "--trips", str(trips), "--fleet", "20"]
    assert main([*argv, "--speed-correction", "1", "--out", str(out), "-q"]) == EXIT_INCOMPLETE
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["complete"] is False and kpis["failure"].startswith("libsumo: Person 'p7'")
    assert kpis["libsumo_errors"] >= 1 and kpis["failure"] in kpis["libsumo_error_messages"]
    assert (out / "requests.parquet").is_file()
    err = capsys.readouterr().err.splitlines()
    assert err == ["sumo-scaling: warning: run incomplete: libsumo: Person 'p7' is not known"]


def test_config_validation():
    from sumo_scaling.core.errors import InputError

    with pytest.raises(InputError, match="fleet"):
        SimulationConfig(fleet=0).validated()
    with pytest.raises(InputError, match="begin"):
        replace(SimulationConfig(), begin_s=100.0, end_s=50.0).validated()
    with pytest.raises(InputError, match="pickup_quantile"):
        SimulationConfig(operator=OperatorParams(pickup_quantile=1.0)).validated()
    with pytest.raises(InputError, match="first_margin_s"):
        SimulationConfig(first_margin_s=-1.0).validated()


def _route_cost_s(net, traveltime_s, edges) -> float:
    idx = net.index(list(edges))
    via = dict(zip(zip(net.arc_from.tolist(), net.arc_to.tolist()), net.arc_via_time_s.tolist()))
    return float(traveltime_s[idx[1:]].sum() + sum(via[a, b] for a, b in zip(idx[:-1], idx[1:])))


def _dispatched_route_ratios(net, tmp_path, meso: bool) -> tuple[list[float], bool]:
    """Cost of 45 dispatched taxi routes over SUMO's fastest, across three periods of random edge
    times; and whether a landmark table was used."""
    import libsumo

    from sumo_scaling.fleet.sumo import apply_traveltimes, start_sumo, write_landmarks

    rng = np.random.default_rng(5)
    periods = [net.free_flow_time_s * rng.uniform(1.0, 4.0, net.n_edges) for _ in range(3)]
    config = SimulationConfig(fleet=1, begin_s=0.0, end_s=600.0, meso=meso)
    served = FleetController(net).served_edge
    landmarks = write_landmarks(net, tmp_path / "landmarks.txt", np.min(periods, axis=0), served)
    start_sumo(net, tmp_path, config, tmp_path / "tripinfo.xml", landmarks)
    edges = np.flatnonzero(served & (net.length_m > 40))
    ratios = []
    try:
        apply_traveltimes(net, periods[0], periods[0])
        for k in range(45):
            tt = periods[k // 15]
            a, b, c = rng.choice(edges, 3)
            libsumo.route.add(f"r{k}", [net.edge_id[a]])
            libsumo.vehicle.add(f"t{k}", f"r{k}", typeID="taxi", depart="now")
            libsumo.person.add(f"p{k}", net.edge_id[b], 1.0)
            libsumo.person.appendDrivingStage(f"p{k}", net.edge_id[c], "taxi")
            libsumo.simulationStep()
            libsumo.simulationStep()
            for _ in range(60):  # a short first meso segment may hold the taxi back a while
                if f"t{k}" in libsumo.vehicle.getIDList():
                    break
                libsumo.simulationStep()
            if k % 15 == 0:
                apply_traveltimes(net, tt, tt, f"t{k}")
            res = [r.id for r in libsumo.person.getTaxiReservations(0) if r.persons == (f"p{k}",)]
            libsumo.vehicle.dispatchTaxi(f"t{k}", res * 2)
            route = libsumo.vehicle.getRoute(f"t{k}")
            start = route[libsumo.vehicle.getRouteIndex(f"t{k}")]
            # SUMO's own router on the period's times (edge.adaptTraveltime)
            to_b = libsumo.simulation.findRoute(start, net.edge_id[b]).edges
            to_c = libsumo.simulation.findRoute(net.edge_id[b], net.edge_id[c]).edges
            fastest = _route_cost_s(net, tt, to_b + to_c[1:])
            ratios.append(_route_cost_s(net, tt, route[route.index(start) :]) / fastest)
    finally:
        libsumo.close()
    log = (tmp_path / "sumo-messages.log").read_text()
    assert "landmark" not in log.lower(), log
    return ratios, landmarks is not None


@pytest.mark.parametrize("meso", [True, False], ids=["meso", "micro"])
def test_taxis_route_on_each_periods_travel_times(setup, tmp_path, meso):
    """Dispatched taxis take the fastest route of the current period, also after a period in
    which some edges were slower (SUMO's router keeps its own edge times)."""
    ratios, with_landmarks = _dispatched_route_ratios(setup[0], tmp_path, meso)
    assert with_landmarks
    assert max(ratios) < 1.0 + 1e-6


def test_taxis_route_by_plain_astar_on_a_network_with_crossings(tmp_path):
    """SUMO numbers crossings and walking areas among its edges: no landmark table is written
    (its rows would not match), and taxis still take each period's fastest route."""
    grid = geo_grid(
        tmp_path / "walk.net.xml",
        number=5,
        netconvert_options=("--sidewalks.guess", "--crossings.guess"),
    )
    net = load_network(grid)
    assert net.n_other_edges > 0
    ratios, with_landmarks = _dispatched_route_ratios(net, tmp_path, meso=True)
    assert not with_landmarks
    assert max(ratios) < 1.0 + 1e-6


def test_scenario_requests_use_the_scenarios_filter_and_matching(midtown_net, root, tmp_path):
    from sumo_scaling.run import fleet_requests
    from sumo_scaling.scenario import load_scenario

    trips = root / "scenarios" / "data" / "yellow_tripdata_2016-06-09_2105.csv"
    net = load_network(midtown_net)

    def requests(extra: str):
        path = tmp_path / "s.toml"
        path.write_text(
            f'[network]\nnet = "{midtown_net}"\n[trips]\nfiles = ["{trips}"]\n'
            f'[calibration]\nmethods = ["mfm"]\n{extra}\n[simulate]\nbegin = "21:00"\n'
        )
        return fleet_requests(load_scenario(path), net, BEGIN, END)

    base, _, dropped = requests("")
    slow, _, slow_dropped = requests("[filter]\nmax_path_speed_mph = 8.0")
    near, _, near_dropped = requests("match_radius_m = 5.0")
    assert slow_dropped["path_speed_above_max"] > dropped["path_speed_above_max"]
    assert near_dropped["unmatched"] > dropped["unmatched"]
    assert len(slow) < len(base) and len(near) < len(base)


def test_simulate_defaults_to_the_requests_span_and_drain(midtown_net, root, tmp_path):
    from sumo_scaling.cli import main

    trips = root / "scenarios" / "data" / "yellow_tripdata_2016-06-09_2105.csv"
    out = tmp_path / "span"
    args = ["simulate", "--net", str(midtown_net), "--trips", str(trips), "--fleet", "20"]
    assert main([*args, "--speed-correction", "1", "--out", str(out), "-q"]) == 0
    kpis = json.loads((out / "kpis.json").read_text())
    requests = pd.read_parquet(out / "requests.parquet")
    first, last = requests.request_time_s.min(), requests.request_time_s.max()
    # the burst's pickups span 21:05:58-21:13:51: from its first minute to 30 min after its end
    assert kpis["config"]["begin_s"] == 60 * (first // 60) == 21 * 3600 + 5 * 60
    assert last + 1800 <= kpis["config"]["end_s"] < last + 1800 + 60
    assert kpis["requests"] == len(requests) and kpis["assigned_at_end"] == 0


def test_pickups_planned_before_a_slower_period_still_hold(setup, tmp_path):
    net, requests, routes = setup
    # free flow for the first 10 minutes, then 3x slower: pickups planned in the last ΔT_max
    # before the change are driven after it
    change = BEGIN + 600
    path = write_weight_file(
        tmp_path / "weights_step.xml",
        "step",
        net.edge_id,
        np.array([BEGIN, change], float),
        600.0,
        np.array([1.0, 3.0])[:, None] * net.free_flow_time_s[None, :],
    )
    res = _run(
        setup, tmp_path, "step", meso=True, traveltimes=TravelTimes.from_weight_file(path, net)
    )
    r = res.requests
    before = r[(r.assigned_s >= change - OperatorParams().max_wait_s) & (r.assigned_s < change)]
    assert len(before) >= 10 and before.assigned_busy.any()
    assert res.kpis["late_cancelled"] <= 0.02 * r.assigned_s.notna().sum()
    # the operator's plans are kept: pickups come by the planned time, give or take a junction
    served = r[r.status == "served"]
    assert (served.pickup_s <= served.planned_pickup_s + 30).mean() >= 0.95


def test_pickups_are_planned_with_the_lateness_the_operator_sees(setup, tmp_path):
    # SUMO drives every edge 1.3x slower than the operator plans; once it has seen its pickups
    # come late, planning with the 95th percentile of that lateness keeps most pickups in time
    net, requests, routes = setup
    tt, slow = _uniform(net, 1.5, tmp_path), _uniform(net, 1.5 * 1.3, tmp_path)
    late_share = {}
    for q in (0.0, 0.95):
        config = SimulationConfig(
            fleet=40, begin_s=BEGIN, end_s=END, operator=OperatorParams(pickup_quantile=q)
        )
        r = simulate(net, requests, routes, config, tt, tmp_path / f"q{q}", driving=slow).requests
        later = r[r.assigned_s >= BEGIN + 600]  # after the first pickups
        assert len(later) >= 30
        late_share[q] = (later.status == "late").mean()
    assert late_share[0.95] < 0.25 < late_share[0.0]


def test_a_sweep_in_local_processes_gives_the_bytes_of_one_process(setup, tmp_path):
    from sumo_scaling.fleet.sweep import run_sweep

    net, requests, routes = setup
    config = SimulationConfig(begin_s=BEGIN, end_s=BEGIN + 600)
    nets = [TravelTimes.free_flow(net)]
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}"
        run_sweep(net, requests, routes, config, [10, 20], nets, out, tune_speeds=False, jobs=jobs)
    for name in ("sweep.csv", "free_10/kpis.json", "free_20/requests.parquet"):
        assert (tmp_path / "jobs2" / name).read_bytes() == (tmp_path / "jobs1" / name).read_bytes()
