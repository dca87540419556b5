"""The old-setup studies of experiments/: the plan, the measures, resuming, parking, the report."""
import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))

from studies import evaluate, execute, plan, report  # noqa: E402


def test_every_method_of_a_study_gets_the_same_budget_seeds_and_hparams():
    for study in ("main", "ablation", "agents", "fullbudget"):
        for task in plan.TASKS:
            specs = [(m, s) for m, s in plan.runs_for(study, [task])]
            for n in {s.num_agents for _, s in specs}:
                at_n = [(m, s) for m, s in specs if s.num_agents == n]
                seeds = {}
                for m, s in at_n:
                    seeds.setdefault(m, []).extend(s.seeds)
                assert len({tuple(sorted(v)) for v in seeds.values()}) == 1, (study, task, n)
                assert len({s.total_steps for _, s in at_n}) == 1
                hps = {json.dumps(h.to_dict(), sort_keys=True) for _, s in at_n
                       for _, h in s.members()}
                assert len(hps) == 1
                cfgs = {json.dumps({**s.config().to_dict(), "method": None, "net": None},
                                   sort_keys=True) for _, s in at_n}
                assert len(cfgs) == 1
                # networks: their defaults in the old setup (Collection: no pair term), except
                # what the studies pin
                old = lambda m: {"pair_term": "none"} if task == "collection" and m != "hpn" else {}
                assert all(s.config().net == {**plan.OLD_NET, **old(s.method),
                                              **plan.STUDY_NET.get(s.method, {}),
                                              **({"x_scale": 0.02} if s.method in plan.OLD_X_SCALE
                                                 else {})} for _, s in at_n)


def test_large_n_runs_train_one_seed_per_program():
    big = [s for _, s in plan.runs_for("agents", ["rendezvous"]) if s.num_agents == 30]
    assert big and all(len(s.seeds) == 1 for s in big)
    assert len({s.run_id for s in big}) == len(big)


def test_study_budgets():
    assert plan.budget("main", "rendezvous") == plan.Budget(400_000, (0, 1, 2, 3, 4), 150_000)
    for task in ("pursuit", "collection"):
        b = plan.budget("main", task)
        assert b.total_steps >= 600_000 and len(b.seeds) >= 3
    for task in plan.TASKS:        # agent count: half the main budget, the same seeds for all N
        assert plan.budget("agents", task).total_steps == plan.budget("main", task).total_steps // 2
    with pytest.raises(ValueError, match="scale"):
        plan.budget("main", "rendezvous", "huge")
    with pytest.raises(ValueError, match="study"):
        plan.runs_for("nonsense")


def test_variants_differ_from_the_main_hepn_run_only_in_their_net_settings():
    for task in plan.TASKS:
        main = dict(plan.runs_for("main", [task]))["hepn"]
        variants = plan.runs_for("variants", [task])
        assert [v for v, _ in variants] == list(plan.VARIANTS)
        for name, spec in variants:
            assert set(spec.seeds) <= set(main.seeds) and spec.total_steps == main.total_steps
            assert name in spec.run_id and spec.run_id != main.run_id
            cfg, ref = spec.config().to_dict(), main.config().to_dict()
            assert {k: v for k, v in cfg["net"].items()} == {**ref["net"], **dict(spec.net)}
            assert {**cfg, "net": None} == {**ref, "net": None}
            assert [h.to_dict() for _, h in spec.members()] == \
                [h.to_dict() for s, h in main.members() if s in spec.seeds]


def test_a_study_command_defaults_to_the_tasks_the_study_covers():
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "reproduce", os.path.join(os.path.dirname(__file__), "..", "experiments", "reproduce.py"))
    reproduce = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(reproduce)
    assert reproduce.parse(["variants", "--report-only"]).tasks == ["rendezvous"]
    assert reproduce.parse(["fullbudget"]).tasks == ["pursuit", "collection"]
    for study in ("all", "main", "agents", "report", "results", "park"):
        assert reproduce.parse([study]).tasks == list(plan.TASKS)
    assert reproduce.parse(["variants", "--tasks", "pursuit"]).tasks == ["pursuit"]


def test_runs_are_shared_between_studies():
    main = {m: s.run_id for m, s in plan.runs_for("main", ["rendezvous"])}
    abl = {m: s.run_id for m, s in plan.runs_for("ablation", ["rendezvous"])}
    assert abl["hepn"] == main["hepn"]
    assert abl["gpn"] == main["graphsage"]            # the paper's GPN row is GraphSAGE
    queue = plan.queue()
    ids = [spec.run_id for _, spec in queue]
    assert len(ids) == len(set(ids))                  # each run trained once
    assert ids[:5] == [main[m] for m in plan.MAIN_METHODS]   # Rendezvous main comes first
    agents = [spec for study, spec in queue if study == "agents"]
    assert {spec.num_agents for spec in agents[-15:]} == {30}  # the N = 30 runs come last
    pos = {(study, spec.task, spec.num_agents): i for i, (study, spec) in enumerate(queue)}
    # agent counts 5-20 before the Pursuit/Collection sweeps, N = 30 after the other studies
    assert pos[("agents", "collection", 20)] < pos[("sensitivity", "pursuit", 10)]
    assert pos[("sensitivity", "collection", 10)] < min(
        i for i, (study, spec) in enumerate(queue) if study == "agents" and spec.num_agents == 30)
    assert pos[("sensitivity", "rendezvous", 10)] < pos[("agents", "rendezvous", 5)]
    assert len(agents) == len(plan.AGENT_COUNTS[:-1]) * 15 + 15 * 3   # N = 30 split by seed


def test_sweep_members_are_coefficient_major_in_one_run():
    (_, spec), = plan.runs_for("sensitivity", ["rendezvous"])
    members = spec.members()
    assert len(members) == len(plan.COEFS) * len(spec.seeds)
    assert [h.partition_coef for _, h in members[:len(spec.seeds)]] == [0.0] * len(spec.seeds)
    assert [s for s, _ in members[:len(spec.seeds)]] == list(spec.seeds)


def test_converged_and_checkpoint_measures():
    y = np.array([np.nan, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0])
    x = np.arange(len(y)) * 100.0
    assert report.converged(y, total_updates=20) == pytest.approx(9.5)   # last 10% = 2 updates
    assert report.at_steps(x, y, 450) == pytest.approx(np.mean([0, 1, 2, 3]))
    assert np.isnan(report.at_steps(x, y, -1))
    assert np.isnan(report.at_steps(x, y, 1200))    # not reached yet: no early value
    s = report.smooth(np.array([1.0, 3.0, np.nan, 5.0]), k=2)
    assert s.tolist() == [1.0, 2.0, 3.0, 5.0]


def test_a_cell_of_one_seed_runs_says_how_many_seeds_are_done():
    def st(state, steps):
        return {"state": state, "env_steps": steps, "target": 300}
    member = {"converged": -1.0}
    cell = report._cell({"members": {0: member},
                         "status": report.merge_status([st("done", 300), st("new", 0),
                                                        st("new", 0)])})[0]
    assert cell.endswith("(n=1) (partial: 1 of 3 seeds done)")
    assert report.merge_status([st("done", 300)] * 3)["state"] == "done"
    assert report.merge_status([st("new", 0)] * 3)["env_steps"] == 0          # not run
    assert report.merge_status([st("done", 300), st("failed", 10)])["state"] == "failed"
    assert report.merge_status([st("partial", 100)]) == st("partial", 100)    # one run: as is


def test_tail_ratio_sums_the_converged_window_against_brute_force():
    rng = np.random.default_rng(0)
    num, den = rng.integers(0, 5, 40).astype(float), rng.integers(1, 20, 40).astype(float)
    k = int(np.ceil(report.FINAL_FRACTION * 95))
    assert report.tail_ratio(num, den, 95) == pytest.approx(num[-k:].sum() / den[-k:].sum())
    den[-k:] = 0.0
    assert np.isnan(report.tail_ratio(num, den, 95))        # no finished episode: no rate
    num[-1] = np.nan
    den[-1] = 2.0
    assert np.isnan(report.tail_ratio(num, den, 95))        # NaN rows are skipped


def test_a_cell_of_one_seed_runs_averages_the_done_seeds_only():
    done, half, new = ({"state": "done"}, {0: {"converged": -10.0}}), \
        ({"state": "partial"}, {0: {"converged": -50.0}}), ({"state": "new"}, {})
    cell = report.merged_members([done, half, new])
    assert [m["converged"] for m in cell.values()] == [-10.0]
    both = report.merged_members([done, done])
    assert [m["converged"] for m in both.values()] == [-10.0, -10.0]
    # before any seed is done, the cell shows the unfinished runs' progress
    assert [m["converged"] for m in report.merged_members([half, new]).values()] == [-50.0]


def test_status_and_report_of_an_empty_store(tmp_path):
    spec = plan.runs_for("main", ["rendezvous"])[0][1]
    assert execute.status(spec, str(tmp_path))["state"] == "new"
    os.makedirs(spec.directory(str(tmp_path)))
    with open(os.path.join(spec.directory(str(tmp_path)), execute.FAILED), "w") as f:
        json.dump({"reason": "stalled"}, f)
    assert execute.status(spec, str(tmp_path))["state"] == "failed"
    path = str(tmp_path / "RESULTS.md")
    with open(path, "w") as f:
        f.write("# Another part\n\nkept as it is\n\n" + report.HEADING + "\n\nold text\n")
    report.write(str(tmp_path), path)
    text = open(path).read()
    assert text.startswith("# Another part\n\nkept as it is\n\n" + report.HEADING)
    assert "old text" not in text and text.count(report.HEADING) == 1
    assert f"0 of {len(plan.queue())} training runs finished" in text and "FAILED" in text
    assert "| HEPN | FAILED |" in open(tmp_path / "main" / "table.md").read()


def test_results_md_shows_a_study_table_and_its_companion(tmp_path):
    agents = tmp_path / "agents"
    agents.mkdir()
    (agents / "table2.md").write_text("# Table 2 title\n\n| a |\n|---|\n| t2-body |\n")
    text = open(report.results_md(str(tmp_path), str(tmp_path / "RESULTS.md"))).read()
    assert "t2-body" in text and "Table 2 title" not in text and "Not run yet" in text
    (agents / "captures_pursuit.md").write_text("# Pursuit captures\n\n| b |\n|---|\n| cap-body |\n")
    text = open(report.results_md(str(tmp_path), str(tmp_path / "RESULTS.md"))).read()
    assert text.index("t2-body") < text.index("**Pursuit captures**") < text.index("cap-body")


def test_stability_counts_spiking_updates_per_member(tmp_path):
    spec = plan.runs_for("main", ["rendezvous"])[0][1]
    os.makedirs(spec.directory(str(tmp_path)))
    kls = {0: [0.002, 3.0, 0.001, 1e5], 1: [0.001, 0.004, 0.9, float("nan")]}
    with open(os.path.join(spec.directory(str(tmp_path)), "metrics.jsonl"), "w") as f:
        for member, values in kls.items():
            for u, kl in enumerate(values):
                f.write(json.dumps({"member": member, "seed": member, "update": u + 1,
                                    "env_steps": 3200 * (u + 1), "approx_kl": kl}) + "\n")
    rows = report.stability(str(tmp_path), plan.TASKS, "paper").to_dict("records")
    assert [(r["seed"], r["updates"], r["spikes"]) for r in rows] == [(0, 4, 2), (1, 3, 0)]
    assert rows[0]["max_kl"] == 1e5 and rows[1]["max_kl"] == 0.9
    text = open(tmp_path / "stability" / "table.md").read()
    assert f"`{spec.run_id}` | 7 | 2 / 0 | 1e+05" in text


def test_cached_evaluation_is_redone_when_the_run_was_retrained(tmp_path):
    run = tmp_path / "run"
    (run / "actors" / "seed0").mkdir(parents=True)
    (run / "actors" / "seed0" / "actor.msgpack").write_bytes(b"first policy")
    calls = []

    def compute():
        calls.append(1)
        return [{"seed": 0, "eval_return": -float(len(calls))}]

    cache = str(tmp_path / "evals" / "run.json")
    rows, _, new = evaluate.cached(cache, compute, evaluate.actors_fingerprint(str(run)))
    assert new and rows[0]["eval_return"] == -1.0
    rows, _, new = evaluate.cached(cache, compute, evaluate.actors_fingerprint(str(run)))
    assert not new and rows[0]["eval_return"] == -1.0 and len(calls) == 1
    (run / "actors" / "seed0" / "actor.msgpack").write_bytes(b"retrained policy")
    rows, _, new = evaluate.cached(cache, compute, evaluate.actors_fingerprint(str(run)))
    assert new and rows[0]["eval_return"] == -2.0
    assert evaluate.actors_fingerprint(str(tmp_path / "pruned")) is None    # actors not kept:
    rows, _, new = evaluate.cached(cache, compute, None)                   # the cache as it is
    assert not new and rows[0]["eval_return"] == -2.0


def _fake_done_run(spec, root, evals: dict):
    """A finished run (summary + one exported actor) with its evaluations already cached:
    ``evals`` = {cache path: rows}."""
    d = spec.directory(root)
    os.makedirs(os.path.join(d, "actors", "seed0"))
    with open(os.path.join(d, "actors", "seed0", "actor.msgpack"), "wb") as f:
        f.write(spec.run_id.encode())
    target = spec.config().num_updates * spec.config().batch_steps
    with open(os.path.join(d, "summary.json"), "w") as f:
        json.dump({"env_steps": target, "actors": ["seed0"]}, f)
    for path, rows in evals.items():
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w") as f:
            json.dump({"rows": rows, "wall_s": 1.0,
                       "fingerprint": evaluate.actors_fingerprint(d)}, f)


def test_pursuit_capture_share_of_the_evaluations_is_tabled(tmp_path):
    root = str(tmp_path)
    share = {"hepn": (0.25, 0.0625), "graphsage": (0.0, 0.5)}   # per seed, per method

    def rows(m, n=10):
        return [{"seed": s, "num_agents": n, "eval_return": -1.0, "eval/d_min_mean": 2.0,
                 "eval/d_max_mean": 3.0, "eval/d_mean_mean": 2.5,
                 "eval_terminated": share.get(m, (0.0, 0.0))[s] * n / 10} for s in (0, 1)]

    for m, spec in plan.runs_for("behaviour", ["pursuit"], "paper"):
        if m == "gcs":
            continue   # not run
        evals = {os.path.join(root, "behaviour", "evals", f"{spec.run_id}.json"): rows(m)}
        if m in plan.TRANSFER_METHODS:
            evals.update({os.path.join(root, "transfer", "evals", f"{spec.run_id}-N{n}.json"):
                          rows(m, n) for n in plan.transfer_counts("paper")})
        _fake_done_run(spec, root, evals)
    assert report.behaviour(root, ["pursuit"], "paper") == 4.0   # cached, nothing evaluated
    text = open(tmp_path / "behaviour" / "captures_pursuit.md").read()
    assert "| HEPN | 15.6 ± 9.4 (n=2) | 25.0, 6.2 |" in text
    assert "| GraphSAGE | 25.0 ± 25.0 (n=2) | 0.0, 50.0 |" in text
    assert "| MLP | 0.0 ± 0.0 (n=2) | 0.0, 0.0 |" in text and "| GCS | not run |" in text
    with open(tmp_path / "behaviour" / "table3.csv") as f:
        head, first = f.readline().strip().split(","), f.readline().strip().split(",")
    assert float(first[head.index("captured")]) == 0.25
    report.transfer(root, ["pursuit"], "paper")
    text = open(tmp_path / "transfer" / "transfer.md").read().split("capture within")[1]
    assert "| HEPN | 7.8 ± 4.7 (n=2) | 15.6 ± 9.4 (n=2) | 31.2 ± 18.8 (n=2) |" in text


def test_a_killed_training_session_keeps_its_timing_and_resumes(tmp_path):
    """timing.json is written after every block: a session that dies mid-run still records its
    wall time, code version and updates, and the next session resumes from its checkpoint."""
    spec = plan.RunSpec("rendezvous", "mlp", 3, (0,), 320, "tiny")     # 4 updates, 2 chunks

    def killed():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        execute.train(spec, str(tmp_path), block_chunks=1, on_block=killed)
    d = spec.directory(str(tmp_path))
    with open(os.path.join(d, "timing.json")) as f:
        first = json.load(f)["sessions"]
    assert len(first) == 1 and first[0]["from_update"] == 0 and first[0]["to_update"] == 2
    assert first[0]["wall_s"] > 0 and "commit" in first[0] and first[0]["device"]
    assert execute.status(spec, str(tmp_path))["state"] == "partial"
    assert execute.train(spec, str(tmp_path), block_chunks=1) == "done"
    with open(os.path.join(d, "timing.json")) as f:
        sessions = json.load(f)["sessions"]
    assert [(s["from_update"], s["to_update"]) for s in sessions] == [(0, 2), (2, 4)]
    assert execute.wall_seconds(d) == pytest.approx(sum(s["wall_s"] for s in sessions))


def test_a_parked_run_resumes_in_a_fresh_checkout_exactly(tmp_path):
    """A fresh checkout has only what git keeps (no checkpoints/, no JSONL) and metric rows
    written after the parked step: resuming from parked/ drops those rows and ends bit for bit
    where an uninterrupted run ends; the finished run deletes its parked copy."""
    import shutil
    spec = plan.RunSpec("rendezvous", "mlp", 3, (0,), 480, "tiny")     # 6 updates, 3 chunks
    whole, machine, fresh = (str(tmp_path / name) for name in ("whole", "machine", "fresh"))
    assert execute.train(spec, whole, block_chunks=1) == "done"

    blocks = []

    def killed_after(n):
        def on_block():
            blocks.append(1)
            if len(blocks) == n:
                raise KeyboardInterrupt
        return on_block

    with pytest.raises(KeyboardInterrupt):
        execute.train(spec, machine, block_chunks=1, on_block=killed_after(1))
    d = spec.directory(machine)
    assert execute.park_all(machine) == {spec.run_id: 2}
    with pytest.raises(KeyboardInterrupt):             # trains on past the parked step
        execute.train(spec, machine, block_chunks=1, on_block=killed_after(2))
    assert execute.last_logged_steps(d) == 4 * 80
    kept = spec.directory(fresh)
    os.makedirs(kept)
    for name in os.listdir(d):
        if name in ("config.json", "metrics.csv", "eval.csv", "timing.json"):
            shutil.copy(os.path.join(d, name), kept)
    shutil.copytree(os.path.join(d, execute.PARKED), os.path.join(kept, execute.PARKED))
    assert execute.status(spec, fresh)["state"] == "partial"
    assert execute.train(spec, fresh, block_chunks=1) == "done"
    assert not os.path.exists(os.path.join(kept, execute.PARKED))
    ref = spec.directory(whole)
    for name in ("metrics.csv", "eval.csv", os.path.join("actors", "seed0", "actor.msgpack")):
        with open(os.path.join(ref, name), "rb") as a, open(os.path.join(kept, name), "rb") as b:
            assert a.read() == b.read(), name
    assert execute.park_all(fresh) == {}                 # nothing unfinished is left to park
    shutil.copytree(os.path.join(d, execute.PARKED), os.path.join(kept, execute.PARKED))
    assert execute.park_all(fresh) == {} and not os.path.exists(os.path.join(kept, execute.PARKED))


def test_fullbudget_runs_are_the_main_runs_at_the_paper_budget_queued_last():
    for task in plan.TASKS:
        full = dict(plan.runs_for("fullbudget", [task]))
        if task not in plan.FULLBUDGET_TASKS:
            assert not full                    # Rendezvous's main runs already have the budget
            continue
        assert tuple(full) == plan.FULLBUDGET_METHODS
        main = dict(plan.runs_for("main", [task]))
        for m, spec in full.items():
            assert spec.total_steps == plan.PAPER_CHECKPOINTS[task][1] == 2_100_000
            assert spec.seeds == main[m].seeds and spec.run_id != main[m].run_id
            assert {**spec.config().to_dict(), "total_steps": 0} == \
                {**main[m].config().to_dict(), "total_steps": 0}
            assert [h.to_dict() for _, h in spec.members()] == \
                [h.to_dict() for _, h in main[m].members()]
    studies = [study for study, _ in plan.queue()]
    assert studies[-4:] == ["fullbudget"] * 4 and "fullbudget" not in studies[:-4]


def test_device_script_plans_the_paper_budgets_and_rejects_bad_runs():
    import device_runs
    runs = device_runs.parse_runs(device_runs.DEFAULT_RUNS, plan.TASKS, ("hepn", "mlp"))
    assert runs[0] == ("pursuit", "hepn")
    specs = device_runs.specs(runs, seeds=3, scale="paper")
    assert {s.total_steps for s in specs} == {2_100_000}
    assert all(s.seeds == (0, 1, 2) and s.num_agents == 10 for s in specs)
    # the same schedule and hyper-parameters as the CPU main study, only the budget differs
    main = dict(plan.runs_for("main", ["pursuit"]))["hepn"]
    assert {**specs[0].config().to_dict(), "total_steps": 0} == \
        {**main.config().to_dict(), "total_steps": 0}
    # the same runs as the fullbudget study, so their folders land in its table
    full = {(s.task, s.method): s.run_id for t in plan.FULLBUDGET_TASKS
            for _, s in plan.runs_for("fullbudget", [t])}
    assert {(s.task, s.method): s.run_id for s in specs} == full
    with pytest.raises(SystemExit, match="pursuit:bogus"):
        device_runs.parse_runs("pursuit:bogus", plan.TASKS, ("hepn",))
