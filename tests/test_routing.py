import numpy as np
from synthetic import make_trips, shortest_routes

from sumo_scaling.calibration.methods import used_columns
from sumo_scaling.core.matching import Candidates, EdgeMatcher
from sumo_scaling.core.network import load_network
from sumo_scaling.core.routing import Router


def _single(edges, pos):
    edges = np.asarray(edges)[:, None]
    return Candidates(edges, np.asarray(pos, float)[:, None], np.zeros(edges.shape))


def test_router_lengths_equal_libsumo_findroute(midtown_net):
    net = load_network(midtown_net)
    rng = np.random.default_rng(3)
    o = rng.integers(0, net.n_edges, 300)
    d = rng.integers(0, net.n_edges, 300)
    keep = o != d
    o, d = o[keep], d[keep]
    ref = shortest_routes(midtown_net, [(net.edge_id[a], net.edge_id[b]) for a, b in zip(o, d)])
    ref_len = np.array([length if edges else np.nan for edges, length in ref])
    routes = Router(net).route(_single(o, np.zeros(len(o))), _single(d, net.length_m[d]))
    # full first and last edge: the router's distance is findRoute's route length
    reachable = np.isfinite(ref_len)
    assert reachable.mean() > 0.8
    np.testing.assert_array_equal(routes.ok, reachable)
    np.testing.assert_allclose(routes.distance_m[reachable], ref_len[reachable], atol=0.05)
    same_edges = [
        list(net.edge_id[routes.edges[routes.ptr[i] : routes.ptr[i + 1]]]) == ref[i][0]
        for i in np.flatnonzero(reachable)
    ]
    assert np.mean(same_edges) > 0.95  # the rest are ties of equal length


def test_same_edge_forward_and_loop(grid_net):
    net = load_network(grid_net)
    e = 5
    length = net.length_m[e]
    routes = Router(net).route(_single([e, e], [10.0, 150.0]), _single([e, e], [100.0, 20.0]))
    assert routes.ok.all()
    assert routes.distance_m[0] == np.float64(90.0)
    # going backwards on one edge means driving around a block: longer than the edge itself
    assert routes.distance_m[1] > length
    loop = routes.edges[routes.ptr[1] : routes.ptr[2]]
    assert loop[0] == e and loop[-1] == e and len(loop) >= 4
    m = routes.matrix(net.n_edges)
    np.testing.assert_allclose(m[0].sum(), 90.0 / length)


def test_float_noise_shares_are_left_out_of_the_route_matrix(grid_net):
    """A pickup at the very end of its edge drives none of it: the route starts on that edge, but
    the matrix holds no share of it, so the fits do not take the edge for observed."""
    net = load_network(grid_net)
    o, d = 5, 12
    at_end = net.length_m[o] * (1 - 1e-12)
    routes = Router(net).route(_single([o, o], [at_end, 10.0]), _single([d, d], [50.0, 50.0]))
    assert routes.ok.all()
    assert routes.edges[routes.ptr[0]] == o
    m = routes.matrix(net.n_edges)
    assert m[0, o] == 0 and m[1, o] > 0
    assert o not in used_columns(m[:1], net.free_flow_time_s)[0]
    np.testing.assert_allclose(m[0] @ net.length_m, (m[1] @ net.length_m) - (at_end - 10.0))


def test_route_matrix_fractions_match_distance(midtown_net):
    trips, net = make_trips(midtown_net, np.ones(load_network(midtown_net).n_edges), 150, seed=1)
    matcher = EdgeMatcher(net)
    px, py = net.lonlat_to_xy(trips.pickup_longitude, trips.pickup_latitude)
    dx, dy = net.lonlat_to_xy(trips.dropoff_longitude, trips.dropoff_latitude)
    rec = trips.trip_distance.to_numpy() * 1609.344
    routes = Router(net).route(matcher.candidates(px, py), matcher.candidates(dx, dy), rec)
    m = routes.matrix(net.n_edges)
    edge_part = m @ net.length_m
    # route distance = traversed edge lengths + junction lanes, so never below the edge part
    assert np.all(routes.distance_m[routes.ok] >= edge_part[routes.ok] - 1e-6)
    assert np.median(np.abs(routes.distance_m - rec)) < 1.0


def test_candidates_and_recorded_distance_beat_nearest_edge(midtown_net):
    """With GPS noise, choosing among candidates by recorded distance avoids one-way detours."""
    trips, net = make_trips(midtown_net, np.ones(load_network(midtown_net).n_edges), 300, seed=2)
    rng = np.random.default_rng(0)
    px, py = net.lonlat_to_xy(trips.pickup_longitude, trips.pickup_latitude)
    dx, dy = net.lonlat_to_xy(trips.dropoff_longitude, trips.dropoff_latitude)
    px, py, dx, dy = (v + rng.normal(0, 8, len(v)) for v in (px, py, dx, dy))
    rec = trips.trip_distance.to_numpy() * 1609.344
    matcher = EdgeMatcher(net)
    router = Router(net)
    within = {}
    for k in (1, 4):
        r = router.route(matcher.candidates(px, py, k=k), matcher.candidates(dx, dy, k=k), rec)
        within[k] = np.mean(np.abs(r.distance_m - rec) <= 100)
    assert within[4] >= 0.9
    assert within[4] > within[1] + 0.1


def test_matcher_finds_the_edge_a_point_lies_on(grid_net):
    from synthetic import point_on_edge

    net = load_network(grid_net)
    rng = np.random.default_rng(0)
    edges = rng.integers(0, net.n_edges, 200)
    pos = rng.uniform(0.05, 0.95, 200) * net.length_m[edges]
    xy = np.array([point_on_edge(net, e, p) for e, p in zip(edges, pos)])
    c = EdgeMatcher(net).candidates(xy[:, 0], xy[:, 1])
    np.testing.assert_array_equal(c.edge[:, 0], edges)
    np.testing.assert_allclose(c.pos_m[:, 0], pos, atol=0.5)
    # the opposite direction of the two-way street is a candidate too
    assert np.mean((c.edge[:, 1:] >= 0).any(axis=1)) > 0.95
