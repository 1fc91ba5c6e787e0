import subprocess

import numpy as np
import pytest

from sumo_scaling.core.errors import InputError
from sumo_scaling.core.network import build_network, load_network, sumo_binary


def test_build_west_oakland_and_cache(root, tmp_path):
    osm = root / "nets" / "west-oakland" / "west-oakland.osm.gz"
    net_file = build_network(osm, net_file=tmp_path / "wo.net.xml.gz")
    stamp = net_file.stat().st_mtime_ns
    assert build_network(osm, net_file=tmp_path / "wo.net.xml.gz") == net_file
    assert net_file.stat().st_mtime_ns == stamp, "unchanged inputs must reuse the cached network"
    cfg = tmp_path / "changed.netccfg"
    cfg.write_text(
        (root / "nets" / "west-oakland" / "netconvert.netccfg")
        .read_text()
        .replace('<geometry.remove value="true"/>', "")
    )
    build_network(osm, net_file=tmp_path / "wo.net.xml.gz", config_file=cfg)
    assert net_file.stat().st_mtime_ns != stamp, "changed options must rebuild"
    net = load_network(net_file)
    assert net.n_edges > 20
    assert np.all(net.length_m > 0) and np.all(net.speed_mps > 0)
    assert net.passenger.all()
    assert len(net.arc_from) > net.n_edges / 2
    assert np.all(net.arc_via_length_m >= 0)


def test_concurrent_imports_into_one_cache_each_leave_a_whole_network(root, tmp_path):
    from concurrent.futures import ProcessPoolExecutor
    from functools import partial

    osm = root / "nets" / "west-oakland" / "west-oakland.osm.gz"
    net_file = tmp_path / "wo.net.xml.gz"
    with ProcessPoolExecutor(4) as pool:
        built = list(pool.map(partial(build_network, net_file=net_file), [osm] * 4))
    assert built == [net_file] * 4
    assert load_network(net_file).n_edges > 20
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")], "temporary files"


def test_loaded_arrays_are_kept_beside_the_network_while_its_bytes_stay(grid_net, tmp_path):
    from sumo_scaling.core import network

    net_file = tmp_path / "grid.net.xml"
    net_file.write_bytes(grid_net.read_bytes())
    parsed = load_network(net_file)
    cache = tmp_path / "grid.net.xml.arrays.npz"
    assert cache.is_file()
    kept = load_network(net_file)
    for name in network._ARRAYS:
        a, b = getattr(parsed, name), getattr(kept, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert isinstance(kept.edge_id[0], str) and kept.path == net_file
    assert (kept.proj_parameter, kept.net_offset) == (parsed.proj_parameter, parsed.net_offset)
    # other bytes: read afresh (a speed halved shows), and the cache replaced
    text = net_file.read_text()
    edge = text.index('<edge id="' + str(parsed.edge_id[0]))
    lane_speed = text.index('speed="', edge) + len('speed="')
    end = text.index('"', lane_speed)
    speed = float(text[lane_speed:end])
    net_file.write_text(text[:lane_speed] + str(speed / 2) + text[end:])
    changed = load_network(net_file)
    assert changed.speed_mps[0] == pytest.approx(speed / 2)
    assert load_network(net_file).speed_mps[0] == pytest.approx(speed / 2)
    cache.write_bytes(b"not a cache")
    assert load_network(net_file).speed_mps[0] == pytest.approx(speed / 2)


def test_a_network_whose_arrays_cannot_be_kept_is_parsed_each_time(grid_net, tmp_path):
    net_file = tmp_path / "grid.net.xml"
    net_file.write_bytes(grid_net.read_bytes())
    parsed = load_network(grid_net)
    (tmp_path / "grid.net.xml.arrays.npz").mkdir()  # no file can be read or renamed there
    for _ in range(2):
        net = load_network(net_file)
        assert np.array_equal(net.speed_mps, parsed.speed_mps)
        assert np.array_equal(net.arc_via_time_s, parsed.arc_via_time_s)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid.net.xml", "grid.net.xml.arrays.npz"]


def test_lonlat_round_trip(midtown_net):
    net = load_network(midtown_net)
    x, y = net.lonlat_to_xy([-73.985, -73.99], [40.748, 40.75])
    lon, lat = net.xy_to_lonlat(x, y)
    np.testing.assert_allclose(lon, [-73.985, -73.99], atol=1e-9)
    np.testing.assert_allclose(lat, [40.748, 40.75], atol=1e-9)
    x0, y0, x1, y1 = net.conv_boundary
    assert np.all((x > x0) & (x < x1) & (y > y0) & (y < y1))


def test_edge_cells_are_the_cells_its_shape_crosses(grid_net):
    net = load_network(grid_net)
    cells, ij = net.edge_cells(250.0)
    # a 200 m block edge lies in one or two 250 m cells, never none
    per_edge = np.asarray(cells.sum(axis=1)).ravel()
    assert per_edge.min() >= 1 and per_edge.max() <= 3
    for e in range(net.n_edges):
        shape = net.shape_xy[net.shape_start[e] : net.shape_start[e + 1]]
        got = {tuple(ij[c]) for c in cells[e].indices}
        ends = {tuple(np.floor(p / 250.0).astype(int)) for p in shape[[0, -1]]}
        assert ends <= got, e  # both ends' cells
        lo, hi = np.floor(shape.min(axis=0) / 250.0), np.floor(shape.max(axis=0) / 250.0)
        assert all((lo <= c).all() and (c <= hi).all() for c in map(np.array, got)), e


def test_network_without_projection_is_rejected(tmp_path):
    raw = tmp_path / "plain.net.xml"
    subprocess.run(
        [sumo_binary("netgenerate"), "--grid", "--grid.number", "3", "-o", str(raw)],
        check=True,
        capture_output=True,
    )
    with pytest.raises(InputError, match="no geo-projection"):
        load_network(raw)


def test_not_a_network(tmp_path):
    bad = tmp_path / "x.net.xml"
    bad.write_text("<html><body>nope</body></html>")
    with pytest.raises(InputError, match="not a SUMO network"):
        load_network(bad)
    with pytest.raises(InputError, match="not found"):
        load_network(tmp_path / "missing.net.xml")
