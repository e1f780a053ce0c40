"""`obfn-sil montecarlo` and `obfn-sil fleet` (issue 18): results independent of workers and
chunking, resume, a killed worker loses nothing, a 3x3 deployment."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
from pathlib import Path

import pytest

from sil_plant.fleet import montecarlo as mc
from sil_plant.sil_cli import main as sil_main

SPEC = {
    "campaign": {"duration_s": 0.3, "chunk_size": 2, "seed": 7},
    "grid": {"controller": ["PPATC"], "fault": ["abrupt", "off"], "thruster": [1, 4, 6], "onset_s": [0.1]},
}


def _rows(path):
    rows = mc.read_rows(path)
    for r in rows:  # NaN != NaN: compare as text
        for k, v in r.items():
            if isinstance(v, float) and math.isnan(v):
                r[k] = "nan"
    return rows


def test_spec_seeds_come_from_the_index():
    _, runs = mc.parse_spec(SPEC)
    assert [r.index for r in runs] == list(range(6))
    again = mc.parse_spec({**SPEC, "campaign": {**SPEC["campaign"], "chunk_size": 5}})[1]
    assert [(r.current_seed, r.model_seed) for r in runs] == [(r.current_seed, r.model_seed) for r in again]
    draws = mc.parse_spec(
        {
            "campaign": {"seed": 3},
            "draws": {"n": 5, "thruster": [1, 2, 3], "onset_s": {"min": 1.0, "max": 2.0}},
        }
    )[1]
    assert all(1.0 <= r.onset_s <= 2.0 and r.thruster in (1, 2, 3) for r in draws)


SPECS = Path(__file__).resolve().parents[1] / "scenarios" / "montecarlo"


@pytest.mark.parametrize(
    ("name", "n_runs", "chunk", "duration_s"),
    [("thrusters.toml", 32, 16, 10.0), ("ten_thousand.toml", 10000, 1000, 60.0)],
)
def test_the_shipped_specs_load_as_their_headers_say(name, n_runs, chunk, duration_s):
    """The campaign files in scenarios/montecarlo parse, with the runs their comments promise
    (ten_thousand.toml: issue 18's 10 000 runs of the whole 60 s spiral, each fault in range)."""
    camp, runs = mc.load_spec(SPECS / name)
    assert (len(runs), camp.chunk_size, camp.duration_s) == (n_runs, chunk, duration_s)
    assert {r.controller for r in runs} == {"PPATC"} and {r.thruster for r in runs} == set(range(1, 9))
    if name == "ten_thousand.toml":
        assert {r.fault for r in runs} == {"abrupt", "incipient"}
        assert all(5.0 <= r.onset_s <= 50.0 and 0.2 <= r.severity <= 0.8 for r in runs)
        assert len({(r.current_seed, r.model_seed) for r in runs}) == n_runs  # every run its own draw


def test_chunking_does_not_change_results(tmp_path):
    camp, runs = mc.parse_spec(SPEC)
    mc.run_campaign(camp, runs, tmp_path / "a", workers=0, progress=False)
    camp5, runs5 = mc.parse_spec({**SPEC, "campaign": {**SPEC["campaign"], "chunk_size": 5}})
    mc.run_campaign(camp5, runs5, tmp_path / "b", workers=0, progress=False)
    assert _rows(tmp_path / "a" / "runs.parquet") == _rows(tmp_path / "b" / "runs.parquet")


def test_resume_skips_finished_chunks(tmp_path):
    camp, runs = mc.parse_spec(SPEC)
    out = tmp_path / "r"
    first = mc.run_campaign(camp, runs, out, workers=0, progress=False)
    assert first["chunks_run"] == 3
    (out / "chunks" / "0001.parquet").unlink()
    mtime = (out / "chunks" / "0000.parquet").stat().st_mtime_ns
    second = mc.run_campaign(camp, runs, out, workers=0, progress=False)
    assert (second["chunks_run"], second["chunks_skipped"]) == (1, 2)
    assert (out / "chunks" / "0000.parquet").stat().st_mtime_ns == mtime
    summary = json.loads((out / "summary.json").read_text())
    lo, hi = summary["p_hold_by_controller"][0]["wilson95"]
    assert 0.0 <= lo <= summary["p_hold_by_controller"][0]["p_hold"] <= hi <= 1.0


@pytest.mark.slow
def test_one_and_two_workers_and_a_killed_worker_equal_serial(tmp_path):
    from dask.distributed import Client, LocalCluster

    camp, runs = mc.parse_spec(SPEC)
    mc.run_campaign(camp, runs, tmp_path / "serial", workers=0, progress=False)
    serial = _rows(tmp_path / "serial" / "runs.parquet")
    mc.run_campaign(camp, runs, tmp_path / "one", workers=1, progress=False)
    assert _rows(tmp_path / "one" / "runs.parquet") == serial

    killed = []

    def kill_one(done, client):
        if done == 1 and not killed:  # a worker that is still busy with a chunk
            pids = client.run(os.getpid)
            busy = client.processing()
            addr = next((a for a, keys in busy.items() if keys), next(iter(pids)))
            os.kill(pids[addr], signal.SIGKILL)
            killed.append((pids[addr], len(busy.get(addr, ()))))

    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
        ) as cl,
        Client(cl) as client,
    ):
        mc.run_campaign(camp, runs, tmp_path / "two", client=client, progress=False, on_chunk=kill_one)
    assert killed and killed[0][1] >= 1, killed  # the killed worker had a chunk in hand
    assert _rows(tmp_path / "two" / "runs.parquet") == serial


def test_fleet_3x3(tmp_path):
    out = tmp_path / "fleet"
    rc = sil_main(
        [
            "fleet",
            "--grid",
            "3x3",
            "--spacing",
            "4",
            "--duration",
            "0.5",
            "--depth",
            "0.3",
            "--fault-rate",
            "0.5",
        ]
        + ["--out", str(out)]
    )
    assert rc == 0
    with open(out / "nodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 9
    need = {"node", "target_x", "target_y", "target_z", "landed_error_m", "violations", "rearms", "fault"}
    assert need | {"fault_detected", "energy_J"} <= set(rows[0])
    assert {float(r["target_x"]) for r in rows} == {-4.0, 0.0, 4.0}
    assert {r["fault_detected"] for r in rows} <= {"0", "1"}  # the vehicle's detector ran on each node
    assert all(r["fault_detected"] == "0" for r in rows if r["fault"] == "none")
    for name in ("landing_error_map.png", "error_cdf.png", "funnel_lost.png", "summary.json"):
        assert (out / name).stat().st_size > 0


def test_batched_controllers_compare_in_one_campaign(tmp_path):
    """PPATC, ATC and PID through the kernel in one spec: a row each, all from the kernel."""
    spec = {"campaign": {"duration_s": 0.3, "seed": 1}, "grid": {"controller": ["PPATC", "ATC", "PID"]}}
    camp, runs = mc.parse_spec(spec)
    mc.run_campaign(camp, runs, tmp_path, workers=0, progress=False)
    rows = mc.read_rows(tmp_path / "runs.parquet")
    assert sorted(r["controller"] for r in rows) == ["ATC", "PID", "PPATC"]
    assert {r["engine"] for r in rows} == {"kernel"}


def test_unbatched_controller_flies_campaign_fly(tmp_path):
    from sil_plant.experiments import campaign

    before = campaign.case_fault, campaign.FAULTED_THRUSTER
    spec = {
        "campaign": {"duration_s": 0.3, "seed": 1},
        "grid": {"controller": ["PPATC-paper"], "thruster": [2]},
    }
    camp, runs = mc.parse_spec(spec)
    mc.run_campaign(camp, runs, tmp_path, workers=0, progress=False)
    (row,) = mc.read_rows(tmp_path / "runs.parquet")
    assert row["engine"] == "scalar" and row["controller"] == "PPATC-paper" and row["thruster"] == 2
    assert (campaign.case_fault, campaign.FAULTED_THRUSTER) == before


def _toml(spec: dict) -> str:
    def val(v):
        return "[" + ", ".join(val(x) for x in v) + "]" if isinstance(v, list) else json.dumps(v)

    return "".join(
        f"[{table}]\n" + "".join(f"{k} = {val(v)}\n" for k, v in body.items()) + "\n"
        for table, body in spec.items()
    )


@pytest.mark.slow
def test_montecarlo_cli_on_an_existing_scheduler_equals_serial(tmp_path):
    """`obfn-sil montecarlo SPEC --scheduler ADDRESS`: a cluster started here (two worker processes),
    the CLI pointed at its scheduler only; the runs file equals the serial run's, and the scheduler
    did run the campaign's chunks (its task prefixes name them)."""
    from dask.distributed import Client, LocalCluster

    spec = tmp_path / "spec.toml"
    spec.write_text(_toml(SPEC))
    serial, remote = tmp_path / "serial", tmp_path / "remote"
    assert sil_main(["montecarlo", str(spec), "--workers", "0", "--no-progress", "--out", str(serial)]) == 0
    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
        ) as cl,
        Client(cl) as client,
    ):
        rc = sil_main(
            [
                "montecarlo",
                str(spec),
                "--scheduler",
                cl.scheduler_address,
                "--no-progress",
                "--out",
                str(remote),
            ]
        )
        prefixes = client.run_on_scheduler(lambda dask_scheduler: sorted(dask_scheduler.task_prefixes))
    assert rc == 0
    assert any(p.startswith("obfn-mc") for p in prefixes), prefixes
    assert _rows(remote / "runs.parquet") == _rows(serial / "runs.parquet")
    assert (remote / "runs.parquet").read_bytes() == (serial / "runs.parquet").read_bytes()


@pytest.mark.slow
def test_fleet_split_over_two_workers_equals_one_batch_bit_for_bit():
    """`obfn-sil fleet --workers 2`: the nodes in two batches on a local Dask cluster (two worker
    processes), merged: every per-node metric equals the one-process batch's bit for bit."""
    import numpy as np

    from sil_plant.fleet import deploy

    targets = deploy.grid_targets(2, 3, 4.0, (0.0, 0.0, 0.0), 1.0)
    vehicles = deploy.plan(targets, 0.0, 0.75, 0.5, 3)
    one = deploy.fly_deployment(vehicles, 0.75, True)
    two = deploy.fly_batches(vehicles, 0.75, True, workers=2, min_per_worker=1)
    for name in ("outside", "rearms", "final_error", "energy_J", "mu_hat", "fault_detected", "false_alarm"):
        assert np.array_equal(getattr(one, name), getattr(two, name)), name
    assert np.array_equal(one.max_error_after_convergence, two.max_error_after_convergence, equal_nan=True)


def _worker_env() -> dict:
    return {
        k: os.environ.get(k) for k in ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")
    }


@pytest.mark.slow  # a LocalCluster's start-up
def test_local_workers_run_one_thread_on_glibcs_own_heap_thresholds(monkeypatch):
    """The embedded cluster's workers: one BLAS/OpenMP thread each, and no MALLOC_TRIM_THRESHOLD_
    (Dask's default 65536 fixes glibc's thresholds, and a batch's per-tick temporaries were then
    faulted in afresh every tick: 72.5 M page faults in the 10 000-run campaign), even where a
    nanny started earlier in this process has left Dask's value in its environment."""
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    with mc._client(1, None) as client:
        (env,) = client.run(_worker_env).values()
    assert env == {"MALLOC_TRIM_THRESHOLD_": None, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    assert os.environ["MALLOC_TRIM_THRESHOLD_"] == "65536"  # this process's own left as it was
