"""Network descriptions validate their input and build cached SUMO files."""
import xml.etree.ElementTree as ET

import pytest

from endurl.sim.networks import BottleneckNetwork, RingNetwork


@pytest.mark.parametrize("density", [200.0, 250.0, 0.0, -5.0])
def test_ring_rejects_impossible_density(density):
    with pytest.raises(ValueError, match="density"):
        RingNetwork.from_density(density)


def test_ring_rejects_negative_length():
    with pytest.raises(ValueError, match="length"):
        RingNetwork(length_m=-10)


def test_ring_length_from_density():
    assert RingNetwork.from_density(84.6).length_m == pytest.approx(22000 / 84.6)


@pytest.mark.parametrize("q", [0.0, -100.0])
def test_bottleneck_rejects_nonpositive_inflow(q):
    with pytest.raises(ValueError, match="inflow"):
        BottleneckNetwork(inflow_veh_per_h=q)


@pytest.mark.parametrize("p", [1.0, 1.5, -0.1])
def test_bottleneck_rejects_penetration_outside_unit_interval(p):
    with pytest.raises(ValueError, match="penetration"):
        BottleneckNetwork(penetration=p)


def test_ring_network_has_four_edges_summing_to_length(tmp_path, monkeypatch):
    monkeypatch.setenv("ENDURL_CACHE", str(tmp_path))
    files = RingNetwork(length_m=271.6).build()
    lanes = ET.parse(files.net).getroot().findall("./edge/lane")
    normal = [lane for lane in lanes if not lane.get("id").startswith(":")]
    assert len(normal) == 4
    assert sum(float(lane.get("length")) for lane in normal) == pytest.approx(271.6, abs=1e-3)
    # cached: a second build reuses the same file
    assert RingNetwork(length_m=271.6).build().net == files.net


def test_bottleneck_geometry_and_zipper_merges(tmp_path, monkeypatch):
    monkeypatch.setenv("ENDURL_CACHE", str(tmp_path))
    files = BottleneckNetwork(penetration=0.2).build()
    root = ET.parse(files.net).getroot()
    edges = {e.get("id"): e for e in root.findall("edge") if e.get("function") != "internal"}
    assert [len(edges[n].findall("lane")) for n in ("start", "approach", "pre_merge", "middle", "narrow")] == [8, 8, 8, 4, 2]
    zippers = [j for j in root.findall("junction") if j.get("type") == "zipper"]
    assert len(zippers) == 2
    cons = {(c.get("from"), c.get("fromLane"), c.get("to")): c.get("toLane")
            for c in root.findall("connection") if not c.get("from").startswith(":")}
    assert cons[("pre_merge", "5", "middle")] == "2" and cons[("middle", "3", "narrow")] == "1"
    flows = {f.get("id"): float(f.get("vehsPerHour")) for f in ET.parse(files.routes).getroot().findall("flow")}
    assert flows == pytest.approx({"hv": 2880.0, "rv": 720.0})
    emission = {t.get("emissionClass") for t in ET.parse(files.routes).getroot().findall("vType")}
    assert emission == {"HBEFA3/PC_G_EU4"}
