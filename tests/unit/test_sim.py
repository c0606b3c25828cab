"""The simulator: determinism, on-disk formats (Euro-PVI JSON, nuScenes tables) and physics sanity.

Tiny profiles (a few sequences) keep it fast; the interaction statistics of the default sizes
are measured by bench/simulate.py, not here.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pvi.data import schema
from pvi.params import load_params
from pvi.sim import engine as eng
from pvi.sim.config import load_config
from pvi.sim.engine import simulate
from pvi.sim.europvi import valtest_ids
from pvi.data.splits import load_val_ids
from pvi.sim.generate import (build_scenario, nuscenes_scene_names, plan_jobs, simulate_dataset,
                              simulate_tables, jobs_from_params)
from pvi.sim.nuscenes import TABLES, token
from pvi.sim.scenario import AgentSpec, Scenario, VehicleSpec
from pvi.sim.world import KIND, StreetFrame, generate_world

REPO = Path(__file__).resolve().parents[2]
FIXTURE = REPO.parent / "shared" / "data" / "real" / "nuscenes-keyframe" / "v1.0-mini"  # the real keyframe
VAL_IDS = REPO / "data" / "europvi_val_ids.json"
BASE = load_params(REPO / "params.yaml")


def tiny(seed: int | None = None) -> dict:
    """The default params with a few sequences per dataset."""
    p = copy.deepcopy(BASE)
    p["datasets"]["europvi"]["val_ids"] = str(VAL_IDS)
    p["datasets"]["europvi"]["source"] = "simulated"
    p["datasets"]["nuscenes"]["source"] = "simulated"
    p["simulate"]["europvi"].update(n_train=2, n_valtest=3)
    p["simulate"]["nuscenes"].update(n_train=2, n_val=1)
    p["simulate"]["workers"] = 1
    if seed is not None:
        p["seed"] = seed
    return p


def files(root: Path) -> dict[str, str]:
    return {str(f.relative_to(root)): hashlib.sha256(f.read_bytes()).hexdigest()
            for f in sorted(root.rglob("*")) if f.is_file()}


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("sim")
    p = tiny()
    for d in ("europvi", "nuscenes"):
        simulate_dataset(d, p, root / "a" / d)
    return {"root": root, "europvi": root / "a" / "europvi", "nuscenes": root / "a" / "nuscenes"}


# ------------------------------------------------------------------------------------ ids, config

def test_valtest_ids_official_rule():
    val = load_val_ids(VAL_IDS)
    ids = valtest_ids(285, val)
    assert len(ids) == 285 and len(set(ids)) == 285 and ids == sorted(ids)
    assert set(val) <= set(ids)
    others = [i for i in ids if i not in set(val)]
    assert len(others) == 185
    # the 185 smallest non-negative integers that are not validation ids
    expected = [k for k in range(400) if k not in set(val)][:185]
    assert others == expected
    assert max(ids) == 292  # the largest official val id
    assert valtest_ids(6, val) == [0, 1, 2, 3, 4, 5]  # small profile: 1, 3, 4 val; 0, 2, 5 test
    assert valtest_ids(0, val) == []


def test_nuscenes_names_are_official():
    names = nuscenes_scene_names(3, 2)
    assert names == {"train": ["scene-0001", "scene-0002", "scene-0004"], "val": ["scene-0003", "scene-0012"]}
    with pytest.raises(ValueError, match="n_val"):
        nuscenes_scene_names(1, 151)


@pytest.mark.parametrize("mutate, match", [
    (lambda s: s["peds"].pop("speed_mps"), r"simulate\.europvi\.peds: missing keys \['speed_mps'\]"),
    (lambda s: s["peds"].update(speeed=1), r"simulate\.europvi\.peds: unknown keys \['speeed'\]"),
    (lambda s: s["peds"].update(speed_mps=[2.0, 1.0]), r"simulate\.europvi\.peds\.speed_mps: low 2\.0 > high 1\.0"),
    (lambda s: s["world"].update(street_width_m="wide"), r"simulate\.europvi\.world\.street_width_m"),
    (lambda s: s.update(frame_step_s=0.15), r"frame_step_s: must be a positive multiple"),
    (lambda s: s["annotation"].update(noise_m=float("nan")), r"noise_m: must be finite"),
])
def test_config_errors_name_the_key(mutate, match):
    p = tiny()
    mutate(p["simulate"]["europvi"])
    with pytest.raises(ValueError, match=match):
        load_config("europvi", p)


def test_not_simulated_writes_only_the_note(tmp_path):
    p = tiny()
    p["datasets"]["europvi"]["source"] = "real"
    (tmp_path / "train.json").write_text("stale")
    simulate_dataset("europvi", p, tmp_path)
    assert sorted(f.name for f in tmp_path.iterdir()) == ["NOT_SIMULATED.txt"]
    assert "real" in (tmp_path / "NOT_SIMULATED.txt").read_text()


# ----------------------------------------------------------------------------------- determinism

def test_same_params_same_bytes_any_worker_count(written):
    root = written["root"]
    p = tiny()
    p["simulate"]["workers"] = 2
    for d in ("europvi", "nuscenes"):
        simulate_dataset(d, p, root / "b" / d)
        a, b = files(written[d]), files(root / "b" / d)
        assert a == b, f"{d}: files differ between runs / worker counts"
        assert len(a) > 5


def test_other_seed_other_bytes(written, tmp_path):
    p = tiny(seed=BASE["seed"] + 1)
    simulate_dataset("europvi", p, tmp_path / "europvi")
    assert (tmp_path / "europvi" / "train.json").read_bytes() != (written["europvi"] / "train.json").read_bytes()


# ------------------------------------------------------------------------------------- Euro-PVI

def test_europvi_format(written):
    root = written["europvi"]
    val = load_val_ids(VAL_IDS)
    expected_ids = {"train": ["0", "1"], "valtest": [str(i) for i in valtest_ids(3, val)]}
    for name in ("train", "valtest"):
        doc = json.loads((root / f"{name}.json").read_text())
        assert set(doc) == {"seq_ts_dict", "ts_anno_dict"}
        assert list(doc["seq_ts_dict"]) == expected_ids[name]
        all_ts = [t for ts in doc["seq_ts_dict"].values() for t in ts]
        assert len(all_ts) == len(set(all_ts)) == len(doc["ts_anno_dict"])  # unique within the file
        for seq, ts in doc["seq_ts_dict"].items():
            t = np.array([int(x) for x in ts])
            assert all(isinstance(x, str) for x in ts)
            assert np.all(np.diff(t) == 100_000)  # exact 10 Hz in microseconds
            assert 1.5e15 < t[0] < 1.6e15  # 2019
            ids_per_frame = []
            for x in ts:
                ann = doc["ts_anno_dict"][x]["annotations"]
                ids = [a["inst_id"] for a in ann]
                assert len(ids) == len(set(ids))
                ego = [a for a in ann if a["inst_id"] == 0]
                assert len(ego) == 1 and ego[0]["class"] == "ego"
                for a in ann:
                    assert set(a) == {"inst_id", "pos", "class"}
                    assert isinstance(a["inst_id"], int) and a["class"] in ("ego", "ped", "bike")
                    assert len(a["pos"]) == 3 and all(isinstance(v, float) and np.isfinite(v) for v in a["pos"])
                    assert (a["inst_id"] == 0) == (a["class"] == "ego")
                ids_per_frame.append(ids)
            pose = json.loads((root / "sensors" / name / seq / "pose.json").read_text())
            assert pose["frame"] == "world" and list(pose["poses"]) == ts
            for x in ts:
                pr = pose["poses"][x]
                q = np.array(pr["rotation"])
                assert abs(np.linalg.norm(q) - 1) < 1e-6
                ego = next(a for a in doc["ts_anno_dict"][x]["annotations"] if a["inst_id"] == 0)
                assert pr["translation"] == ego["pos"]  # the ego's pos is the pose's reference point
            world = json.loads((root / "sim" / "world" / name / f"{seq}.json").read_text())
            assert world["schema"] == "pvi-sim-world/1" and world["sequence"] == seq
            assert {"surfaces", "kerbs", "crosswalks", "buildings", "objects", "lanes"} <= set(world)
    # sequences of one file never overlap in time
    doc = json.loads((root / "valtest.json").read_text())
    spans = sorted((int(v[0]), int(v[-1])) for v in doc["seq_ts_dict"].values())
    assert all(b[0] > a[1] for a, b in zip(spans, spans[1:]))


def test_europvi_heading_of_pose_follows_motion(written):
    root = written["europvi"]
    pose = json.loads((root / "sensors" / "train" / "0" / "pose.json").read_text())["poses"]
    xy = np.array([pose[t]["translation"][:2] for t in pose])
    q = np.array([pose[t]["rotation"] for t in pose])
    yaw = 2 * np.arctan2(q[:, 3], q[:, 0])
    step = np.diff(xy, axis=0)
    moving = np.linalg.norm(step, axis=1) > 0.05
    heading = np.arctan2(step[:, 1], step[:, 0])
    err = np.angle(np.exp(1j * (heading - yaw[:-1])))[moving]
    assert moving.any() and np.max(np.abs(err)) < 0.05


# ------------------------------------------------------------------------------------- nuScenes

def _load(root: Path) -> dict[str, list[dict]]:
    return {t: json.loads((root / "v1.0-trainval" / f"{t}.json").read_text()) for t in TABLES}


def test_nuscenes_tables_have_the_official_fields(written):
    if not FIXTURE.is_dir():
        pytest.skip(f"real nuScenes fixture not found at {FIXTURE}")
    tabs = _load(written["nuscenes"])
    for t in TABLES:
        ref = json.loads((FIXTURE / f"{t}.json").read_text())
        assert tabs[t], f"{t} is empty"
        for rec in tabs[t]:
            assert set(rec) == set(ref[0]), f"{t}: fields {sorted(rec)} != fixture {sorted(ref[0])}"
    for t in TABLES:
        if t != "visibility":
            assert all(len(r["token"]) == 32 and int(r["token"], 16) >= 0 for r in tabs[t])
    assert [v["token"] for v in tabs["visibility"]] == ["1", "2", "3", "4"]
    assert token("scene/scene-0001") == token("scene/scene-0001") != token("scene/scene-0002")


def test_nuscenes_links_resolve(written):
    root = written["nuscenes"]
    tabs = _load(root)
    by = {t: {r["token"]: r for r in tabs[t]} for t in TABLES}
    assert sorted(s["name"] for s in tabs["scene"]) == ["scene-0001", "scene-0002", "scene-0003"]
    for sc in tabs["scene"]:
        assert sc["log_token"] in by["log"]
        chain, tok = [], sc["first_sample_token"]
        while tok:
            chain.append(by["sample"][tok])
            tok = by["sample"][tok]["next"]
        assert len(chain) == sc["nbr_samples"] == 40 and chain[-1]["token"] == sc["last_sample_token"]
        ts = np.array([s["timestamp"] for s in chain])
        assert np.all(np.diff(ts) == 500_000)  # 2 Hz keyframes
        assert all(s["scene_token"] == sc["token"] for s in chain)
        assert all(b["prev"] == a["token"] for a, b in zip(chain, chain[1:]))
    sd_by_sample: dict[str, list[dict]] = {}
    for sd in tabs["sample_data"]:
        assert sd["sample_token"] in by["sample"]
        assert sd["ego_pose_token"] == sd["token"] and sd["token"] in by["ego_pose"]
        cs = by["calibrated_sensor"][sd["calibrated_sensor_token"]]
        channel = by["sensor"][cs["sensor_token"]]["channel"]
        assert sd["filename"].startswith(f"samples/{channel}/") and f"__{channel}__{sd['timestamp']}." in sd["filename"]
        assert by["ego_pose"][sd["token"]]["timestamp"] == sd["timestamp"]
        assert by["ego_pose"][sd["token"]]["translation"][2] == 0.0
        for link in ("prev", "next"):
            assert sd[link] == "" or sd[link] in by["sample_data"]
        sd_by_sample.setdefault(sd["sample_token"], []).append(sd)
    for s in tabs["sample"]:
        sds = {by["sensor"][by["calibrated_sensor"][x["calibrated_sensor_token"]]["sensor_token"]]["channel"]: x
               for x in sd_by_sample[s["token"]]}
        assert set(sds) == {"LIDAR_TOP", "CAM_FRONT"}
        assert sds["LIDAR_TOP"]["timestamp"] == s["timestamp"] > sds["CAM_FRONT"]["timestamp"]
        assert sds["CAM_FRONT"]["width"] == 1600 and sds["CAM_FRONT"]["height"] == 900
    for a in tabs["sample_annotation"]:
        assert a["sample_token"] in by["sample"] and a["instance_token"] in by["instance"]
        assert a["visibility_token"] in by["visibility"]
        assert all(t in by["attribute"] for t in a["attribute_tokens"])
        assert len(a["size"]) == 3 and len(a["rotation"]) == 4 and len(a["translation"]) == 3
        for link in ("prev", "next"):
            if a[link]:
                assert by["sample_annotation"][a[link]]["instance_token"] == a["instance_token"]
    cats = {c["token"]: c["name"] for c in tabs["category"]}
    attr = {c["token"]: c["name"] for c in tabs["attribute"]}
    for inst in tabs["instance"]:
        assert inst["category_token"] in cats
        n, tok = 0, inst["first_annotation_token"]
        while tok:
            n, last = n + 1, tok
            tok = by["sample_annotation"][tok]["next"]
        assert n == inst["nbr_annotations"] and last == inst["last_annotation_token"]
    seen = {cats[by["instance"][a["instance_token"]]["category_token"]] for a in tabs["sample_annotation"]}
    assert "human.pedestrian.adult" in seen and "vehicle.car" in seen
    for a in tabs["sample_annotation"]:
        cat = cats[by["instance"][a["instance_token"]]["category_token"]]
        names = [attr[t] for t in a["attribute_tokens"]]
        if cat.startswith("human.pedestrian."):
            assert names in (["pedestrian.moving"], ["pedestrian.standing"])
        if cat == "vehicle.bicycle":
            assert names == ["cycle.with_rider"]
    for m in tabs["map"]:
        assert m["category"] == "semantic_prior" and all(t in by["log"] for t in m["log_tokens"])
        img = cv2.imread(str(root / m["filename"]), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.dtype == np.uint8 and set(np.unique(img)) <= {0, 255} and img.max() == 255
    log = tabs["log"][0]
    assert log["logfile"].startswith(log["vehicle"] + "-2018-")
    assert log["date_captured"] == log["logfile"][5:15]


def test_simulate_tables_match_the_written_files(written):
    seqs, agents = simulate_tables("europvi", tiny(), workers=1)
    assert list(seqs.columns) == list(schema.SEQUENCES) and list(agents.columns) == list(schema.AGENTS)
    assert set(seqs["sequence"]) == {"train/0", "train/1", "valtest/0", "valtest/1", "valtest/2"}
    assert (seqs["dt"] == 0.1).all()
    doc = json.loads((written["europvi"] / "train.json").read_text())
    ts = doc["seq_ts_dict"]["1"][3]
    file_rows = {str(a["inst_id"]) if a["inst_id"] else "ego": a["pos"] for a in doc["ts_anno_dict"][ts]["annotations"]}
    tab = agents[(agents["sequence"] == "train/1") & (agents["frame"] == 3)]
    assert set(tab["instance"]) == set(file_rows)
    for _, r in tab.iterrows():
        assert [r["x"], r["y"], r["z"]] == file_rows[r["instance"]]
    ego_frames = agents[agents["instance"] == "ego"].groupby("sequence").size()
    assert (ego_frames == seqs.set_index("sequence")["n_frames"]).all()


# --------------------------------------------------------------------------------------- physics

def _world(dataset: str = "europvi", width: float = 7.0):
    """A straight empty street (buildings only) of the profile, ``width`` m kerb to kerb."""
    cfg = load_config(dataset, tiny())
    w = dataclasses.replace(cfg.world, curved_prob=0.0, street_width_m=(width, width), parking_side_prob=0.0,
                            side_street_prob=0.0, obstacles_per_seq=(0, 0), crosswalks_per_seq=(0, 0),
                            static_objects_per_seq=(0, 0), sidewalk_width_m=(3.0, 3.0))
    cfg = dataclasses.replace(cfg, world=w)
    world = generate_world(cfg, np.random.default_rng(0), 150.0, "test", "right", StreetFrame(0.0, 0.0, (0.0, 0.0)))
    return cfg, world


def _ego(cfg, world, s0: float, v: float, yields: bool = True) -> VehicleSpec:
    e = cfg.ego
    return VehicleSpec(kind="ego", s0=s0, v_init=v, v_des=v, direction=1, d=world.lanes[world.ego_lane].d,
                       length=e.length_m, width=e.width_m, height=e.height_m, rear=e.rear_overhang_m, yields=yields)


def _run(cfg, world, agents, ego, seconds: float):
    scn = Scenario(world=world, agents=agents, vehicles=[ego], dt=cfg.dt_s, t0=0.0,
                   n_frames=int(round(seconds / cfg.dt_s)), steps_per_frame=1)
    return simulate(scn, cfg)


def test_ego_brakes_and_stops_for_a_pedestrian_in_its_path():
    cfg, world = _world()
    d_lane = world.lanes[world.ego_lane].d
    ped = AgentSpec(cls="ped", category="human.pedestrian.adult", route=np.array([[40.0, d_lane], [40.0, d_lane + 9]]),
                    v0=1.3, radius=0.25, size=(0.6, 0.6, 1.7), intent="stand", stand_s=1e3)
    ego = _ego(cfg, world, 0.0, 8.0)
    r = _run(cfg, world, [ped], ego, 10.0)
    front = r.veh_s[:, 0] + cfg.ego.length_m - cfg.ego.rear_overhang_m
    gap = r.agent_pos[:, 0, 0] - 0.25 - front
    assert gap.min() > 1.0  # stopped short of the pedestrian
    assert r.veh_v[-1, 0] < 1.0  # (it creeps on while the pedestrian steps back from the car)
    assert r.veh_acc[:, 0].min() < -1.0  # it really braked
    assert (r.veh_lead[r.veh_acc[:, 0] < -1.0, 0] == eng.LEAD_AGENT).all()
    # without anyone in the way the ego keeps its speed
    r_free = _run(cfg, world, [], ego, 10.0)
    assert np.allclose(r_free.veh_v[:, 0], 8.0, atol=0.05)


def _crosser(world, s: float):
    d_wait, d_far = -(world.half_width + 0.3), world.half_width + 0.3
    route = np.array([[s - 1.5, -(world.half_width + 1.5)], [s, d_wait], [s, d_far], [s, d_far + 1.2], [s + 400, d_far + 1.2]])
    return AgentSpec(cls="ped", category="human.pedestrian.adult", route=route, v0=1.3, radius=0.25, size=(0.6, 0.6, 1.7),
                     intent="cross", wait_wp=1, cross_span=(d_wait, d_far), gap_s=1.0)


def test_pedestrian_waits_at_the_kerb_for_an_approaching_ego_then_crosses():
    cfg, world = _world()
    ego = _ego(cfg, world, 0.0, 8.0, yields=False)
    r = _run(cfg, world, [_crosser(world, 35.0)], ego, 14.0)
    p = r.agent_pos[:, 0]  # (F, 2)
    corridor = world.lanes[world.ego_lane].d - cfg.ego.width_m / 2 - 0.25  # right edge of the ego's body
    rear = r.veh_s[:, 0] - cfg.ego.rear_overhang_m
    not_passed = rear < p[:, 0] + 0.25
    assert not_passed[0] and not not_passed[-1]
    assert (p[not_passed, 1] < corridor).all()  # never stepped in front of the car
    assert (r.agent_state[not_passed, 0] == eng.STATE_WAIT).any()
    assert p[-1, 1] > world.half_width  # crossed once it had passed
    # with the ego far away the same pedestrian goes at once, before the ego gets there
    r2 = _run(cfg, world, [_crosser(world, 35.0)], _ego(cfg, world, -150.0, 8.0, yields=False), 14.0)
    crossed = np.flatnonzero(r2.agent_pos[:, 0, 1] > world.half_width)
    assert len(crossed) and r2.veh_s[crossed[0], 0] < 0.0
    assert not (r2.agent_state[:, 0] == eng.STATE_WAIT).any()


@pytest.fixture(scope="module")
def rollouts():
    p = tiny()
    p["simulate"]["europvi"].update(n_train=10, n_valtest=0)
    jobs = jobs_from_params("europvi", p)
    out = []
    for job in jobs:
        scn, _ = build_scenario(job)
        out.append((scn, simulate(scn, job.cfg)))
    return out


def test_engine_step_reproduces_the_run_and_takes_another_agent_step():
    """``Engine.step`` (the stepping API of run() and bench/interaction_strength.py's counterfactual):
    stepping by hand to the last frame ends where run() does; a replaced agent step is the one taken."""
    p = tiny()
    p["simulate"]["europvi"].update(n_train=2, n_valtest=0)
    job = next(j for j in jobs_from_params("europvi", p) if build_scenario(j)[0].agents)
    scn, _ = build_scenario(job)
    r = simulate(scn, job.cfg)
    e = eng.Engine(scn, job.cfg)
    assert e.n_steps == e.n_burn + (scn.n_frames - 1) * scn.steps_per_frame + 1
    for k in range(e.n_steps - 1):
        e.step(k)
    np.testing.assert_array_equal(e.pos, r.agent_pos[-1])
    np.testing.assert_array_equal(e.vs, r.veh_s[-1])
    frozen = eng.Engine(scn, job.cfg)
    start = frozen.pos.copy()
    for k in range(frozen.n_steps - 1):
        frozen.step(k, lambda engine, t: None)
    np.testing.assert_array_equal(frozen.pos, start)
    assert not np.array_equal(frozen.pos, e.pos)


def test_pedestrians_do_not_overlap(rollouts):
    worst = np.inf
    for scn, r in rollouts:
        peds = np.array([a.cls == "ped" for a in scn.agents])
        if peds.sum() < 2:
            continue
        p = r.agent_pos[:, peds]  # (F, P, 2)
        d = np.linalg.norm(p[:, :, None] - p[:, None, :], axis=-1)
        d[:, np.arange(peds.sum()), np.arange(peds.sum())] = np.inf
        worst = min(worst, d.min())
    assert 0.3 < worst < np.inf


def test_agents_stay_out_of_buildings_and_parked_cars(rollouts):
    for scn, r in rollouts:
        b = scn.world.boxes
        solid = np.isin(b[:, 6].astype(int), [KIND["building"], KIND["parked_car"]])
        c, h = b[solid, 0:2], b[solid, 2:4]
        p = r.agent_pos.reshape(-1, 2)
        inside = (np.abs(p[:, None, :] - c[None]) < h[None] - 1e-6).all(-1)
        assert not inside.any()


def test_interactions_happen_in_the_europvi_profile(rollouts):
    # the ego brakes harder than 1 m/s^2 in some sequences, pedestrians wait at kerbs
    braked = sum((r.veh_acc[:, 0] < -1.0).any() for _, r in rollouts)
    waited = sum((r.agent_state == eng.STATE_WAIT).any() for _, r in rollouts)
    assert braked >= 2 and waited >= 2


def test_plan_is_independent_of_subsets():
    p = tiny()
    cfg = load_config("europvi", p)
    a = plan_jobs("europvi", cfg, p["seed"], load_val_ids(VAL_IDS))
    big = dataclasses.replace(cfg, n_files={"train": 2, "valtest": 10})
    b = plan_jobs("europvi", big, p["seed"], load_val_ids(VAL_IDS))
    assert [(j.split, j.seq_id, j.duration_s) for j in a[:2]] == [(j.split, j.seq_id, j.duration_s) for j in b[:2]]
    seqs_a = {(j.split, j.seq_id): j.duration_s for j in a}
    seqs_b = {(j.split, j.seq_id): j.duration_s for j in b}
    assert all(seqs_b[k] == v for k, v in seqs_a.items())  # a sequence's draws do not depend on the others
