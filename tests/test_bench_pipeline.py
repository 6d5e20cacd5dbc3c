"""``ofa bench pipeline``'s accounting on a synthetic task timeline (no runtime, no timing)."""

from __future__ import annotations

import pytest

from ofa.bench.pipeline import GOAL_S, OVERHEAD_TERMS, account, summarize

STAGES_MS = {"LOCATE": 100, "POSE": 200, "PRE_MANIPULATION": 10, "PLAN": 300, "MOVE": 2000, "MANIPULATE": 3000,
             "VERIFY": 5}


def synthetic_record(seed: int = 1000) -> dict:
    """A task on the bench clock. The query goes at 10 s, the supervisor starts 20 ms later and
    runs its stages each followed by a 5 ms gap, the reply arrives 10 ms after it ends. MOVE steps
    the robot for 1.0 s of sim time; MANIPULATE publishes a chunk 250 ms in, and the robot steps
    from 260 ms to 2.6 s (2.32 s of sim time) but for 30 ms waiting for a second chunk at 1.53 s."""
    t_query, t = 10.0, 10.02
    status, windows = [], {}
    for name, ms in STAGES_MS.items():
        status.append((t, name, "started"))
        windows[name] = (t, t + ms / 1e3)
        t += ms / 1e3
        status.append((t, name, "done"))
        t += 0.005
    elapsed = t - 10.02
    move_start, manip_start = windows["MOVE"][0], windows["MANIPULATE"][0]
    states = [(t_query - 1.0, 0.0, 0.0)]                                # the hold before the query
    states += [(move_start + 0.01 + 0.019 * i, 0.01 * (i + 1), 0.01 * (i + 1)) for i in range(100)]
    chunks = [manip_start + 0.25, manip_start + 1.53]
    steps = [0.26 + 0.01 * i for i in range(125)] + [1.54 + 0.01 * i for i in range(107)]  # paused for chunk 2
    states += [(manip_start + dt, 1.0 + 0.01 * (i + 1), 0.5) for i, dt in enumerate(steps)]
    states.sort()
    stages = [{"name": n, "ok": True, "ms": ms} for n, ms in STAGES_MS.items()]
    reply = {"ok": True, "success": True, "stages": stages, "elapsed_s": elapsed, "error": None}
    return {"seed": seed, "t_query": t_query, "t_reply": t + 0.01, "reply": reply, "status": status,
            "chunks": chunks, "states": states}


def test_the_terms_add_up_to_the_task_and_motion_is_left_out():
    record = synthetic_record()
    a = account(record)
    assert a["locate"] == pytest.approx(0.1) and a["plan"] == pytest.approx(0.3)
    assert a["first_chunk"] == pytest.approx(0.25)
    assert a["gaps"] == pytest.approx(7 * 0.005)          # the runner's time between (and after) its stages
    assert a["dispatch"] == pytest.approx(0.02 + 0.01)    # before the runner starts and after it ends
    # the second chunk's wait: from the last robot state before it to its arrival
    assert a["later_chunks"] == pytest.approx(0.03)
    assert a["compute_overhead"] == pytest.approx(sum(a[k] for k in OVERHEAD_TERMS))
    # the identity the module docstring states: total - motion = compute overhead + tail
    assert a["total"] - a["motion"] == pytest.approx(a["compute_overhead"] + a["tail"])
    assert a["tail"] == pytest.approx(3.0 - 2.60)                # MANIPULATE after its last robot state
    assert a["motion"] == pytest.approx(2.0 + (2.60 - 0.25 - 0.03))
    assert a["motion_sim"] == pytest.approx(1.0 + 2.32)
    # the first robot state that moved, from the query
    first_move = min(t for t, _, rad in record["states"] if t > 10.0 and rad > 1e-4)
    assert a["query_to_motion"] == pytest.approx(first_move - 10.0)


def test_a_failed_task_has_no_overhead_and_summary_counts_the_goal():
    failed = synthetic_record(1001)
    failed["reply"].update(ok=False, success=False, error="plan failed",
                           stages=[s for s in failed["reply"]["stages"] if s["name"] in ("LOCATE", "POSE")])
    failed["chunks"] = []
    a = account(failed)
    assert a["compute_overhead"] is None and a["first_chunk"] is None and a["locate"] == pytest.approx(0.1)
    summary = summarize([synthetic_record(1000), failed, synthetic_record(1002)])
    assert summary["successes"] == 2 and summary["measured_tasks"] == 2
    overhead = summary["stats"]["compute_overhead"]
    assert overhead["n"] == 2 and overhead["median"] == pytest.approx(account(synthetic_record())["compute_overhead"])
    assert summary["goal_met"] == (overhead["median"] <= GOAL_S)
    assert summary["stats"]["locate"]["n"] == 3
