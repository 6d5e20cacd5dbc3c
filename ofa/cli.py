"""``ofa``: the command line of the runtime.

Exit codes (``shared.exit_codes``): 0 success; 1 the operation ran and failed (a task that did
not succeed, an unhealthy service, an evaluation below ``--min-success``); 2 bad usage; 3 the bus
could not deliver (no responder, timeout); 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

from services.policy.ablation import IMAGE_ABLATIONS
from shared.exit_codes import EXIT_BUS, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE


def new_run_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S") + "-" + uuid.uuid4().hex[:4]


# ---------------------------------------------------------------- up / down / status


def add_twin_arguments(parser) -> None:
    """The twin's sensor and calibration flags (services/sim/revision.py)."""
    from services.sim.revision import SENSORS

    parser.add_argument("--sensor", choices=SENSORS, default=SENSORS[0],
                        help="head camera: zed2 (stereo depth and RGB noise, default) or ideal (a perfect render)")
    parser.add_argument("--exact-calibration", action="store_true",
                        help="no calibration error (default: each scene draws a camera-pose and joint-zero error)")


def twin_settings(args) -> dict:
    return {"sensor": args.sensor, "calibration": "exact" if args.exact_calibration else "drawn"}


def twin_env(args) -> dict:
    settings = twin_settings(args)
    return {"OFA_SIM_SENSOR": settings["sensor"], "OFA_SIM_CALIBRATION": settings["calibration"]}


def launch_options(args):
    from deploy.launcher import LaunchOptions
    from shared.keys import robot_name

    env = twin_env(args)
    if args.mode:
        env["OFA_SIM_MODE"] = args.mode
    policies = policy_overrides(getattr(args, "policy", None))
    if policies is not None:
        env["OFA_POLICIES"] = policies
    return LaunchOptions(
        run_id=args.run_id or new_run_id(),
        runs_root=Path(args.runs),
        robot=robot_name(args.robot),   # the flag, else $OFA_ROBOT, else sim0
        zenoh_port=args.port,
        rerun_port=args.rerun_port,
        web_port=args.web_port,
        rerun=not args.no_rerun and os.environ.get("RERUN", "").lower() != "off",
        acl=args.acl,
        env=env,
    )


def policy_overrides(items: list[str] | None) -> str | None:
    """``OFA_POLICIES`` for the policy service: the environment's, then each ``--policy
    TASK=DIR`` over it, every folder checked to be a checkpoint (a RegistryError names the bad
    one); None when neither names a policy."""
    from services.policy.registry import POLICIES_ENV, build_registry, format_policies, parse_policies

    if not items and not os.environ.get(POLICIES_ENV):
        return None
    policies = parse_policies(os.environ.get(POLICIES_ENV))
    for item in items or []:
        policies.update(parse_policies(item))
    build_registry(policies=policies, shipped_root=None)
    return format_policies(policies)


def cmd_up(args) -> int:
    from deploy.launcher import Launcher, read_state, run_foreground
    from services.policy.registry import RegistryError
    from shared.log import setup_logging

    setup_logging("launcher")
    try:
        options = launch_options(args)
    except RegistryError as exc:
        print(f"ofa up: {exc.message}", file=sys.stderr, flush=True)
        return EXIT_USAGE
    if args.detach:
        return _up_detached(args, options, read_state)

    def on_ready(launcher):
        print_state(launcher.state_dict())
        print_viewer_hint(launcher.state_dict())
        print_acl_hint(launcher.state_dict())
        print("runtime up; Ctrl-C or `ofa down` stops it", flush=True)

    return run_foreground(Launcher(options), on_ready)


def _up_detached(args, options, read_state) -> int:
    """Re-run ``ofa up`` in the background and return once everything is healthy."""
    options.run_dir.mkdir(parents=True, exist_ok=True)
    argv = [a for a in sys.argv[1:] if a not in ("--detach", "-d")]
    cmd = [sys.executable, "-m", "ofa", *argv, "--run-id", options.run_id]
    with open(options.run_dir / "launcher.log", "ab") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
    while True:
        state = read_state(options.runs_root, options.run_id)
        if state and state.get("pid") == proc.pid and state["state"] == "running":
            print_state(state)
            print_viewer_hint(state)
            print_acl_hint(state)
            return EXIT_OK
        if proc.poll() is not None or (state and state["state"] == "failed"):
            print(f"ofa up failed; see {options.run_dir / 'launcher.log'}", file=sys.stderr)
            print((options.run_dir / "launcher.log").read_text()[-2000:], file=sys.stderr)
            return EXIT_FAILED
        time.sleep(0.1)


def print_acl_hint(state: dict) -> None:
    if state.get("acl"):
        print("access control on: clients authenticate, e.g. as the user identity "
              "OFA_ZENOH_USER=operator OFA_ZENOH_PASSWORD=operator-dev (deploy/zenoh/credentials.txt)")


def cmd_down(args) -> int:
    from deploy.launcher import read_state, stop_launcher

    state = read_state(Path(args.runs), args.run_id)
    if state is None:
        print("no runtime is up (no runs/current/launcher.json)")
        return EXIT_OK
    ok = stop_launcher(state)
    print(f"run {state['run_id']} stopped" if ok else f"run {state['run_id']} did not stop", flush=True)
    return EXIT_OK if ok else EXIT_FAILED


def service_health(bus, names, timeout: float = 2.0) -> dict[str, dict]:
    from shared.errors import OfaError

    alive = bus.alive_services(timeout=1.0)
    out = {}
    for name in sorted(set(names) | alive):
        try:
            out[name] = bus.query(bus.keys.health(name), timeout=timeout)
            out[name]["alive"] = name in alive
        except OfaError as exc:
            out[name] = {"name": name, "state": "down", "alive": name in alive, "last_error": exc.message}
    return out


def connect_bus(connect: str | None, robot: str | None):
    """A bus session on the given router (default: the environment's), or None after saying why not."""
    from shared.bus import Bus, BusConfig

    config = BusConfig.from_env(**({"connect": [connect]} if connect else {}), robot=robot)
    try:
        return Bus(config)
    except Exception as exc:
        print(f"cannot reach the router at {', '.join(config.connect)}: {exc}", file=sys.stderr)
        return None


def cmd_status(args) -> int:
    from deploy.graph import bus_services
    from deploy.launcher import read_state

    state = read_state(Path(args.runs), args.run_id)
    connect = args.connect or (state or {}).get("zenoh")
    bus = connect_bus(connect, args.robot)
    if bus is None:
        return EXIT_BUS
    with bus:
        health = service_health(bus, [s.name for s in bus_services()])
        policies = policy_tasks(bus)
    if args.json:
        print(json.dumps({"launcher": state, "services": health, "policies": policies}, indent=2))
    else:
        if state:
            print(f"run {state['run_id']}  launcher pid {state['pid']}  state {state['state']}  router {state['zenoh']}")
        print(f"{'service':<12} {'state':<10} {'alive':<6} {'pid':>7} {'uptime':>9}  last error")
        for name, h in health.items():
            uptime = f"{h['uptime_s']:.1f}s" if "uptime_s" in h else "-"
            print(f"{name:<12} {h['state']:<10} {str(h['alive']).lower():<6} {h.get('pid') or '-':>7} {uptime:>9}  "
                  f"{h.get('last_error') or ''}")
        print_policies(policies)
    healthy = all(h["state"] == "ready" and h["alive"] for h in health.values())
    return EXIT_OK if health and healthy else EXIT_FAILED


def policy_tasks(bus) -> dict | None:
    """The policy service's ``policy/tasks`` (task -> checkpoint), or None when it does not answer."""
    from shared.errors import OfaError

    try:
        return bus.query(bus.keys.policy_tasks, {}, timeout=2.0)
    except OfaError:
        return None


def print_policies(policies: dict | None) -> None:
    from shared.objects.scenes import tasks

    if policies is None:
        print("policies: unknown (the policy service does not answer policy/tasks)")
        return
    print(f"{'task':<16} {'policy':<8} checkpoint")
    for task in tasks():
        entry = policies.get(task)
        if entry:
            print(f"{task:<16} {entry.get('method') or '?':<8} {entry.get('checkpoint')}")
        else:
            print(f"{task:<16} {'-':<8} none: the supervisor refuses it (train one, then ofa up --policy {task}=DIR)")


def cmd_health(args) -> int:
    """One service's health; the compose healthcheck runs this inside the container."""
    from shared.bus import Bus
    from shared.errors import OfaError

    try:
        with Bus() as bus:
            h = bus.query(bus.keys.health(args.service), timeout=args.timeout)
    except OfaError as exc:
        print(json.dumps(exc.to_json()), file=sys.stderr)
        return EXIT_BUS
    except Exception as exc:
        print(f"cannot reach the router: {exc}", file=sys.stderr)
        return EXIT_BUS
    print(json.dumps(h))
    return EXIT_OK if h.get("state") == "ready" else EXIT_FAILED


def print_state(state: dict) -> None:
    print(f"run {state['run_id']}: {state['state']}  (router {state['zenoh']}, robot {state['robot']})")
    for name, s in state["services"].items():
        print(f"  {name:<12} {s['status']:<9} pid {s['pid']}  log {s['log']}")
    if state.get("recording"):
        print(f"  recording: {state['recording']}")


def print_viewer_hint(state: dict) -> None:
    if state.get("web_viewer"):
        print(f"live viewer: open {state['web_viewer']}  (or run `ofa viewer` for the native viewer)")


def cmd_viewer(args) -> int:
    from deploy.launcher import read_state, rerun_cli

    state = read_state(Path(args.runs), args.run_id) or {}
    target = args.file or args.url or state.get("rerun_url") or "rerun+http://127.0.0.1:9876/proxy"
    native = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) and not args.web
    if native:
        cmd = [rerun_cli(), target] if args.file else [rerun_cli(), "--connect", target]
        print(" ".join(cmd), flush=True)
        return subprocess.call(cmd)
    if not args.file and state.get("web_viewer") and not args.url:
        print(f"no display: open the web viewer at {state['web_viewer']}")
        return EXIT_OK
    cmd = [rerun_cli(), "--serve-web", "--web-viewer-port", str(args.web_port), target]
    print(f"no display: serving the web viewer at http://127.0.0.1:{args.web_port} (Ctrl-C stops)", flush=True)
    return subprocess.call(cmd)


# ---------------------------------------------------------------- task


def cmd_task(args) -> int:
    from shared.errors import OfaError

    if not args.instruction and not args.task:
        print("ofa task: give an instruction (ofa task \"grasp the cup\") or --task NAME", file=sys.stderr)
        return EXIT_USAGE
    request = {"task": args.task} if args.task else {"instruction": args.instruction}
    if args.timeout:
        request["timeout_s"] = args.timeout
    bus = connect_bus(args.connect, args.robot)
    if bus is None:
        return EXIT_BUS
    with bus:
        if not args.json:
            bus.subscribe(bus.keys.supervisor_status, lambda s, _k: _print_progress(s))
        try:
            result = bus.query(bus.keys.supervisor_task, request, timeout=(args.timeout or 300) + 10)
        except OfaError as exc:
            print(json.dumps(exc.to_json(), indent=2), file=sys.stderr)
            return EXIT_BUS if exc.code in ("no_responder", "timeout") else EXIT_FAILED
    print(json.dumps(result, indent=2))
    return EXIT_OK if result.get("success") else EXIT_FAILED


def _print_progress(status: dict) -> None:
    stage = status.get("stage", "?")
    detail = status.get("detail", "")
    print(f"[{status.get('elapsed_s', 0):6.2f}s] {stage:<16} {detail}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------- misc


def cmd_keys(_args) -> int:
    from shared.keys import markdown_table

    print(markdown_table())
    return EXIT_OK


def cmd_deploy(args) -> int:
    from deploy.render import render

    stale = render(check=args.check)
    for path in stale:
        print(("stale: " if args.check else "wrote ") + str(path))
    return EXIT_FAILED if (args.check and stale) else EXIT_OK


def cmd_demo(args) -> int:
    from ofa.demo import run_demo
    from shared.log import setup_logging

    setup_logging("demo")
    return run_demo(args.run_id or new_run_id(), Path(args.runs), mode=args.mode, seed=args.seed)


def cmd_collect(args) -> int:
    from ofa.collect import collect
    from shared.log import setup_logging

    setup_logging("collect", level="WARNING")
    result = collect(args.task, args.episodes, Path(args.out), seed=args.seed, split=args.split,
                     keep_failures=args.keep_failures, runs_root=Path(args.runs))
    log = result.pop("attempt_log")
    if args.json:
        print(json.dumps({**result, "attempt_log": log}, indent=2))
    else:
        print(f"{result['task']}: {result['episodes']} episodes in {args.out} "
              f"({result['successes']}/{result['attempts']} attempts succeeded this run, "
              f"{result['episodes_per_minute']:.1f} episodes/min)")
    return EXIT_OK if result["episodes"] >= args.episodes else EXIT_FAILED


def cmd_expert(args) -> int:
    from tqdm import tqdm

    from ofa.expert import load_programs
    from ofa.rollout import expert_trials
    from shared.objects.scenes import task_spec

    programs = load_programs(Path(args.programs)) if args.programs else None
    try:
        task_spec(args.task)  # an unknown task is one clear error, not a failure per seed
    except ValueError as exc:
        print(f"ofa expert: {exc}", file=sys.stderr, flush=True)
        return EXIT_USAGE
    bar = tqdm(total=args.episodes, desc=f"expert {args.task}", unit="ep", disable=None)

    def line(r):
        if "error" in r:
            what = f"FAILED to start: {r['error']}"
        else:
            st = r["status"]
            what = (f"{'success' if r['success'] else 'FAILED'} (lifted at most {100 * st['peak_height']:.1f} cm, "
                    f"held at most {st['longest_hold']:.1f} s, tilt now {st['tilt_deg']:.0f} deg; "
                    f"grasp {r['pre_manipulation']})")
        tqdm.write(f"  seed {r['seed']}: {what}")
        bar.update()

    results = expert_trials(args.task, args.episodes, args.seed, args.split, programs, on_episode=line)
    bar.close()
    ok = sum(r["success"] for r in results)
    print(f"{args.task} ({args.split}): the demonstrator succeeded on {ok}/{len(results)} placements, "
          f"seeds {args.seed}-{args.seed + args.episodes - 1}")
    return EXIT_OK if ok == len(results) else EXIT_FAILED


def cmd_dataset(args) -> int:
    from ofa import dataset_cli

    if args.action == "info":
        return dataset_cli.info(args.root)
    return dataset_cli.view(args.root, args.episode, save=args.save)


def cmd_train(args) -> int:
    """Parsed here, not in build_parser: the trainer's arguments live with it, and importing it
    (torch) for every ofa command would slow them all down."""
    from services.policy.train import add_train_arguments, train_main

    parser = add_train_arguments(argparse.ArgumentParser(prog="ofa train", description="train a policy"))
    return train_main(parser.parse_args(args.train_args))


def cmd_eval(args) -> int:
    from ofa.evaluate import check_arguments, evaluate, markdown, recordings_dir, write_report
    from shared.errors import OfaError
    from shared.log import setup_logging
    from shared.objects.scenes import EVAL_SEED

    setup_logging("eval", level="WARNING")
    try:   # bad arguments are one clear line, before the runtime comes up
        check_arguments(Path(args.policy), args.task, args.table, args.record, args.image_ablation)
    except (ValueError, OfaError) as exc:
        print(f"ofa eval: {exc}", file=sys.stderr, flush=True)
        return EXIT_USAGE
    out = Path(args.out) if args.out else Path(args.runs) / f"eval-{args.task}-{args.split}"
    seed = EVAL_SEED if args.seed is None else args.seed
    report = evaluate(Path(args.policy), args.task, args.split, args.episodes, seed, Path(args.runs),
                      selector=args.selector, recordings=recordings_dir(out), record=args.record, table=args.table,
                      image_ablation=args.image_ablation, **twin_settings(args))
    write_report(report, out)
    print(json.dumps({k: v for k, v in report.items() if k != "records"}, indent=2) if args.json else markdown(report))
    print(f"report: {out.with_suffix('.md')} and {out.with_suffix('.json')}", file=sys.stderr)
    return eval_exit_code(report, args.min_success)


def eval_exit_code(report: dict, min_success: float | None) -> int:
    """EXIT_FAILED when the measured success rate is below ``min_success`` (None: no bar), saying so."""
    if min_success is None or report["success_rate"] >= min_success:
        return EXIT_OK
    print(f"ofa eval: success rate {report['successes']}/{report['episodes']} = {report['success_rate']:.2f} "
          f"is below --min-success {min_success:g}", file=sys.stderr, flush=True)
    return EXIT_FAILED


def cmd_experiment(args) -> int:
    from ofa.experiment import main as run_experiment
    from shared.log import setup_logging

    setup_logging("experiment", level="WARNING")
    return run_experiment(args)


def cmd_bench(args) -> int:
    from ofa.bench import run_bench

    return run_bench(args.what, args)


# ---------------------------------------------------------------- parser


def _add_bus_args(p):
    p.add_argument("--robot", default=None, help="robot namespace (default $OFA_ROBOT or sim0)")
    p.add_argument("--connect", default=None, help="router endpoint (default $OFA_ZENOH_CONNECT or the running launcher's)")


def _add_run_args(p):
    p.add_argument("--runs", default="runs", help="runs folder (default runs/)")
    p.add_argument("--run-id", default=None, help="run id (default: runs/current)")


def build_parser() -> argparse.ArgumentParser:
    from deploy.graph import RERUN_GRPC_PORT, RERUN_WEB_PORT, ZENOH_PORT
    from ofa.evaluate import RECORD_CHOICES
    from services.policy.selectors import SELECTORS
    from shared.objects.scenes import SPLITS, tasks

    task_names = ", ".join(tasks())

    parser = argparse.ArgumentParser(prog="ofa", description="Object-Focus Actor runtime")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("up", help="start the router, the Rerun recorder and every service locally")
    _add_run_args(p)
    p.add_argument("-d", "--detach", action="store_true", help="return once all services are healthy")
    p.add_argument("--robot", type=robot_argument, default=None, help="robot namespace (default $OFA_ROBOT or sim0)")
    p.add_argument("--port", type=int, default=ZENOH_PORT, help="Zenoh router port on 127.0.0.1")
    p.add_argument("--rerun-port", type=int, default=RERUN_GRPC_PORT)
    p.add_argument("--web-port", type=int, default=RERUN_WEB_PORT)
    p.add_argument("--no-rerun", action="store_true", help="no viewer, no recording")
    p.add_argument("--acl", action="store_true", help="run the router with deploy/zenoh/router.json5 access control")
    p.add_argument("--mode", choices=["realtime", "lockstep"], default=None, help="sim time mode")
    p.add_argument("--policy", action="append", default=None, metavar="TASK=DIR",
                   help="the policy checkpoint of a task, over the shipped ones and $OFA_POLICIES (repeatable)")
    add_twin_arguments(p)
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("down", help="stop the runtime started by `ofa up`")
    _add_run_args(p)
    p.set_defaults(func=cmd_down)

    p = sub.add_parser("status", help="list services with their health")
    _add_run_args(p)
    _add_bus_args(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("health", help="one service's health (exit 0 when ready)")
    p.add_argument("service")
    p.add_argument("--timeout", type=float, default=3.0)
    p.set_defaults(func=cmd_health)

    p = sub.add_parser("task", help='run a task: ofa task "grasp the cup"')
    p.add_argument("instruction", nargs="?", default=None)
    p.add_argument("--task", default=None, help="task name instead of an instruction, e.g. grasp_cup")
    p.add_argument("--timeout", type=float, default=None, help="task timeout in seconds")
    p.add_argument("--json", action="store_true", help="print only the JSON result")
    _add_bus_args(p)
    p.set_defaults(func=cmd_task)

    p = sub.add_parser("viewer", help="open the live Rerun viewer (native with a display, else web)")
    _add_run_args(p)
    p.add_argument("--file", default=None, help="open a recording (.rrd) instead of the live stream")
    p.add_argument("--url", default=None, help="gRPC URL of a Rerun proxy")
    p.add_argument("--web", action="store_true", help="web viewer even when a display exists")
    p.add_argument("--web-port", type=int, default=RERUN_WEB_PORT + 1)
    p.set_defaults(func=cmd_viewer)

    p = sub.add_parser("keys", help="print the key-expression table (Markdown)")
    p.set_defaults(func=cmd_keys)

    p = sub.add_parser("deploy", help="render deploy/compose.yaml and the router config from the service graph")
    p.add_argument("action", choices=["render"])
    p.add_argument("--check", action="store_true", help="only report files that differ")
    p.set_defaults(func=cmd_deploy)

    p = sub.add_parser("collect", help="record demonstrations of a task through the runtime (LeRobot v3.0)")
    p.add_argument("task", help=task_names)
    p.add_argument("--episodes", type=int, required=True, help="successful episodes wanted in the dataset")
    p.add_argument("--out", required=True, help="dataset folder (resumed when it exists)")
    p.add_argument("--seed", type=int, default=0, help="first scene seed")
    p.add_argument("--split", default="in", choices=SPLITS)
    p.add_argument("--keep-failures", action="store_true", help="keep failed attempts, flagged success=false")
    p.add_argument("--runs", default="runs")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("expert", help="the demonstrator's success rate on seeded placements, in this process (no runtime)")
    p.add_argument("task", help=task_names)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0, help="first scene seed")
    p.add_argument("--split", default="in", choices=SPLITS)
    p.add_argument("--programs", default=None, help="a programs file to try instead of ofa/data/expert.json")
    p.set_defaults(func=cmd_expert)

    p = sub.add_parser("dataset", help="inspect a dataset: info, or view an episode in Rerun")
    p.add_argument("action", choices=["info", "view"])
    p.add_argument("root")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--save", default=None, help="view: write the replay to this .rrd instead of a viewer")
    p.set_defaults(func=cmd_dataset)

    p = sub.add_parser("train", help="train a policy (ofa, its ablations, act) on a dataset (ofa train --help)",
                       add_help=False)
    p.add_argument("train_args", nargs=argparse.REMAINDER)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="success rate of a policy checkpoint in the twin, through the supervisor")
    p.add_argument("--policy", required=True, help="checkpoint folder")
    p.add_argument("--task", required=True, help=task_names)
    p.add_argument("--split", default="in", choices=SPLITS)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=None,
                   help="first scene seed (default: the evaluation seeds, apart from those demonstrations use)")
    p.add_argument("--selector", choices=SELECTORS, default=None, help="action selection (default: the service's)")
    p.add_argument("--out", default=None, help="report path without suffix (default runs/eval-TASK-SPLIT)")
    p.add_argument("--table", type=json_argument, default=None, metavar="JSON",
                   help='one table look for every episode, e.g. \'{"texture": null, "rgba": [0.78, 0.66, 0.5, 1]}\' '
                        "(the same scenes on another table)")
    p.add_argument("--record", choices=RECORD_CHOICES, default="failures",
                   help="which episodes get a Rerun recording, in OUT-recordings/ (default: the failed ones)")
    p.add_argument("--min-success", type=rate_argument, default=None, metavar="RATE",
                   help="exit 1 when the measured success rate (0..1) is below RATE")
    p.add_argument("--image-ablation", choices=IMAGE_ABLATIONS, default="none",
                   help="replace the images the policy sees: grey (constant), shuffle (another episode's); "
                        "does the checkpoint use its image?")
    add_twin_arguments(p)
    p.add_argument("--runs", default="runs")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("experiment", help="a paper experiment end to end (collect, train, eval; cached, resumable)")
    p.add_argument("name", metavar="table1|position|background|demos")
    p.add_argument("--tasks", nargs="+", default=None, help="only these tasks (default: the experiment's)")
    p.add_argument("--methods", nargs="+", default=None, help="only these methods (default: the experiment's)")
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes per cell")
    p.add_argument("--train-steps", type=int, default=None, help="training steps (default: the trainer's)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads for training")
    p.add_argument("--root", default="experiments", help="datasets, checkpoints and reports (default experiments/)")
    p.add_argument("--results-dir", default="docs/results", help="where <experiment>.md and .png go")
    p.add_argument("--dry-run", action="store_true", help="print the plan and what is cached; run nothing")
    p.add_argument("--results-only", action="store_true", help="only rewrite the results from existing reports")
    p.add_argument("--remeasure", action="store_true",
                   help="build and evaluate cells the results ledger (docs/results/cells.json) already holds")
    p.set_defaults(func=cmd_experiment)

    from ofa.demo import DEMO_SEED
    from shared.objects.scenes import SHOWCASE_SEEDS

    p = sub.add_parser("demo", help="the main job: bring the runtime up, run the demo, shut down (make demo)")
    _add_run_args(p)
    p.add_argument("--seed", type=int, default=DEMO_SEED,
                   help=f"the Grasp Cup scene (default {DEMO_SEED}; showcase seeds {SHOWCASE_SEEDS.start}…: "
                        f"scenes no demonstration or evaluation used)")
    # lockstep: on a 2-core machine the revision-3 sim (stereo depth, sensor noise) falls behind the
    # wall clock with the whole pipeline running, and the realtime demo then fails more often than not
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep",
                   help="sim time: lockstep (default; the sim waits for the pipeline) or realtime (the wall clock)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("bench", help="benchmarks, side by side in one run")
    p.add_argument("what", choices=["bus", "sim", "perception", "planner", "pipeline"])
    p.add_argument("--json", action="store_true")
    p.add_argument("--repeats", type=int, default=50, help="bus: samples per measurement")
    p.add_argument("--seconds", type=float, default=5.0, help="sim: sim seconds per measurement")
    p.add_argument("--scenes", type=int, default=3, help="perception: seeds per task and split")
    p.add_argument("--problems", type=int, default=200, help="planner: planning problems")
    p.add_argument("--tasks-count", type=int, default=5, help="pipeline: tasks through the supervisor")
    p.add_argument("--task", default="grasp_cup", help="pipeline: the task to run")
    p.add_argument("--seed", type=int, default=0, help="first seed (pipeline: offset from the evaluation scene seeds)")
    p.set_defaults(func=cmd_bench)
    return parser


def robot_argument(text: str) -> str:
    from shared.keys import robot_name

    try:
        return robot_name(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def rate_argument(text: str) -> float:
    """A success rate: a number from 0 to 1."""
    try:
        rate = float(text)
    except ValueError:
        rate = math.nan
    if not 0.0 <= rate <= 1.0:   # (NaN fails too)
        raise argparse.ArgumentTypeError(f"a success rate from 0 to 1, got {text!r}")
    return rate


def json_argument(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON ({exc.msg} at character {exc.pos}): {text!r}") from None


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["train"]:  # the trainer parses its own arguments (see cmd_train)
        return cmd_train(argparse.Namespace(train_args=argv[1:]))
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
