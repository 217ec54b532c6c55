"""The main job: the three nodes as separate processes run one novelty scenario end to end.

env_node, rule_model_node and policy_node start with loopback-only discovery and a private
domain id; policy_node deploys the shipped pretrained checkpoint and rule_model_node its
rule set (frozen, detector on). This process only watches and steers over ROS: it prints the
pre-novelty returns, injects the novelty through env_node's service, prints the novelty event
(which rule broke, what differed), follows the adaptation with a progress bar, and ends with
a summary (detection delay, real steps to adapt, final return). It writes a results JSON and a
return-vs-steps PNG, then shuts every node down (SIGINT) and checks they exited cleanly.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from worldcloner_ros.agent.lifecycle import META_FILE, RULES_FILE
from worldcloner_ros.experiments.provenance import provenance
from worldcloner_ros.experiments.settings import NOVELTIES, SETTINGS, env_id, shipped_checkpoint
from worldcloner_ros.metrics import EpisodeLog, adaptive_efficiency, asymptotic_performance, moving_average, pre_novelty_performance
from worldcloner_ros.nodes import names, qos
from worldcloner_ros.nodes.codec import WireError, default_codec
from worldcloner_ros.nodes.launcher import NodeProcess, private_domain_id

DEFAULT_NOVELTY = "LavaHurts"  # detected in ~20 steps, adapted in ~1E5 (fits 10 minutes here)
DEFAULT_PRE_STEPS = 20_000
DEFAULT_ADAPT_STEPS = 150_000
DEFAULT_NUM_ENVS = 16
DEFAULT_TIME_LIMIT_S = 540.0
#: Episodes per printed pre-novelty line.
PRINT_EVERY_EPISODES = 100
#: Episodes averaged for "final return".
FINAL_EPISODES = 100
#: Seconds without any progress (episodes, status) before the job gives up.
STALL_S = 120.0
#: Progress bar refresh on a terminal / into a log file (seconds).
PROGRESS_TTY_S, PROGRESS_LOG_S = 0.5, 10.0
#: Seconds between checks while waiting (spin granularity).
SPIN_S = 0.1
RESULTS_FILE = "results.json"
PLOT_FILE = "returns.png"


class MainJob:
    """Starts the nodes, watches their topics, injects the novelty, collects the results."""

    def __init__(self, args: argparse.Namespace) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import String

        self.args = args
        self.env_id = env_id(args.novelty)
        self.codec = default_codec()
        self.out: Path = args.out
        self.domain = private_domain_id("main_job")
        self.checkpoint: Path = args.checkpoint
        if not (self.checkpoint / META_FILE).is_file():
            raise SystemExit(f"no pretrained checkpoint in {self.checkpoint}: run scripts/pretrain --novelty {args.novelty} first")
        self.episodes = EpisodeLog()
        self.events: list[dict[str, Any]] = []
        self.status: dict[str, Any] = {}
        self.injection: dict[str, Any] | None = None
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=self.domain)
        self.node = rclpy.create_node("main_job", namespace=names.NAMESPACE, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.node.create_subscription(String, names.EPISODES, self._on_episode, qos.EPISODES)
        self.node.create_subscription(String, names.NOVELTY, self._on_novelty, qos.NOVELTY)
        self.node.create_subscription(String, names.POLICY_STATUS, self._on_status, qos.POLICY_STATUS)
        self.procs: list[NodeProcess] = []
        self._progress_at = time.monotonic()

    # -- topics -------------------------------------------------------------------------------

    def _on_episode(self, msg: Any) -> None:
        try:
            episode = self.codec.decode("episode_summary", msg.data)
        except WireError as error:
            print(f"[run] ignored a bad episode summary: {error}", file=sys.stderr)
            return
        self.episodes.add(episode["total_steps"], episode["return"], episode["length"])
        self._progress_at = time.monotonic()

    def _on_novelty(self, msg: Any) -> None:
        try:
            self.events.append(self.codec.decode("novelty_event", msg.data))
        except WireError as error:
            print(f"[run] ignored a bad novelty event: {error}", file=sys.stderr)

    def _on_status(self, msg: Any) -> None:
        try:
            self.status = self.codec.decode("policy_status", msg.data)
        except WireError as error:
            print(f"[run] ignored a bad policy status: {error}", file=sys.stderr)
            return
        self._progress_at = time.monotonic()

    # -- steps --------------------------------------------------------------------------------

    def start_nodes(self) -> None:
        logs = self.out / "logs"
        state = self.out / "rule_model_state.json"
        for stale in (state, state.with_name(state.name + ".mode.json")):
            stale.unlink(missing_ok=True)  # a fresh run starts from the shipped rule set
        a = self.args
        specs = (
            ("env_node", {"env_id": self.env_id, "num_envs": a.num_envs, "seed": a.seed}),
            ("rule_model_node", {"env_id": self.env_id, "rules_file": str(self.checkpoint / RULES_FILE), "state_file": str(state),
                                 "generalise_novelty": SETTINGS[a.setting].generalise_novelty}),
            ("policy_node", {"env_id": self.env_id, "checkpoint": str(self.checkpoint), "setting": a.setting, "seed": a.seed,
                             "checkpoint_out": str(self.out / "checkpoint")}),
        )
        print(f"[run] ROS_DOMAIN_ID={self.domain}, discovery on loopback only; node logs in {logs}/")
        for executable, params in specs:
            self.procs.append(NodeProcess(executable, params, self.domain, logs).start())

    def spin_until(self, condition: Any, what: str, deadline: float) -> None:
        while not condition():
            for proc in self.procs:
                if not proc.alive:
                    raise RuntimeError(f"{proc.executable} exited ({proc.returncode}) while waiting for {what}; see {proc.log_path}")
            now = time.monotonic()
            if now > deadline:
                raise TimeoutError(f"time limit reached while waiting for {what}")
            if now - self._progress_at > STALL_S:
                raise TimeoutError(f"no progress for {STALL_S:.0f} s while waiting for {what}")
            self.executor.spin_once(timeout_sec=SPIN_S)

    def pre_novelty(self, deadline: float) -> None:
        print(f"[run] {self.args.novelty} ({self.env_id}), {self.args.num_envs} env copies, checkpoint {self.checkpoint}, setting {self.args.setting}")
        self.spin_until(lambda: self.status.get("mode") == "deploy", "policy_node to deploy its checkpoint", deadline)
        print("[run] policy deployed (frozen); rule model frozen with the novelty detector on")
        printed = 0

        def report() -> bool:
            nonlocal printed
            while len(self.episodes) >= printed + PRINT_EVERY_EPISODES:
                printed += PRINT_EVERY_EPISODES
                window = self.episodes.returns[printed - PRINT_EVERY_EPISODES:printed]
                print(f"[pre-novelty] episodes {printed:5d}, env steps {self.episodes.end_steps[printed - 1]:7d}: mean return {np.mean(window):.3f}")
            return bool(self.episodes.end_steps) and self.episodes.end_steps[-1] >= self.args.pre_steps

        self.spin_until(report, f"{self.args.pre_steps} pre-novelty env steps", deadline)
        if self.events:
            print(f"[run] FALSE DETECTION before injection: {self.events[0]['event']}")

    def inject(self, deadline: float) -> None:
        from std_srvs.srv import Trigger

        client = self.node.create_client(Trigger, names.INJECT_NOVELTY)
        self.spin_until(client.service_is_ready, "the inject_novelty service", deadline)
        future = client.call_async(Trigger.Request())
        self.spin_until(future.done, "the inject_novelty reply", deadline)
        self.injection = self.codec.decode("novelty_injection", future.result().message)
        print(f"[inject] novelty injected into all {self.args.num_envs} copies at env step {self.injection['total_steps']}")

    def detection(self, deadline: float) -> dict[str, Any]:
        before = len(self.events)
        self.spin_until(lambda: len(self.events) > before, "the novelty event", deadline)
        event = self.events[before]
        inner = event["event"]
        delay = event["detected_at_step"] - self.injection["total_steps"]
        state = ", ".join(f"{k}={v}" for k, v in inner["state"].items())
        print(f"[novelty] detected {delay} env steps after injection ({inner['trigger'].replace('_', ' ')}, env copy {event['env_copy']})")
        print(f"[novelty] rule {inner['rule_id']} broke: action '{inner['action']}' in state {state}")
        print(f"[novelty] predicted {inner.get('predicted_outcome')}, observed {inner.get('observed_outcome')}; differing: {', '.join(inner['differing_features']) or 'none'}")
        return event

    def adaptation(self, deadline: float) -> None:
        from tqdm import tqdm

        start = self.injection["total_steps"]
        target = start + self.args.adapt_steps
        self.spin_until(lambda: self.status.get("mode") == "adapt", "policy_node to switch to adaptation", deadline)
        print(f"[adapt] policy_node in adaptation mode: imagination mixing at eta = {SETTINGS[self.args.setting].eta}")
        refresh_s = PROGRESS_TTY_S if sys.stdout.isatty() else PROGRESS_LOG_S
        with tqdm(total=self.args.adapt_steps, unit="step", unit_scale=True, desc="adapting", file=sys.stdout, mininterval=refresh_s) as bar:
            def progress() -> bool:
                done = (self.episodes.end_steps[-1] if self.episodes.end_steps else start) - start
                bar.update(max(0, min(done, self.args.adapt_steps) - bar.n))
                post = [r for s, r in zip(self.episodes.end_steps, self.episodes.returns) if s > start]
                bar.set_postfix(ma10=f"{np.mean(post[-10:]):.3f}" if post else "-", imagined=self.status.get("imagined_steps", 0), refresh=False)
                return done >= self.args.adapt_steps

            self.spin_until(progress, f"{self.args.adapt_steps} post-novelty env steps (to {target})", deadline)

    def stop_nodes(self) -> dict[str, int | None]:
        codes = {}
        for proc in reversed(self.procs):  # policy first: it saves its checkpoint on SIGINT
            codes[proc.executable] = proc.stop()
        self.executor.shutdown()
        self.node.destroy_node()
        import rclpy

        rclpy.try_shutdown(context=self.context)
        return codes

    # -- results ------------------------------------------------------------------------------

    def summary(self, event: dict[str, Any] | None, wall_s: float, exit_codes: dict[str, int | None]) -> dict[str, Any]:
        injected = self.injection["total_steps"] if self.injection else None
        pre, post = self.episodes.split(injected) if injected is not None else (self.episodes, EpisodeLog())
        asymptote = asymptotic_performance(post) if len(post) else None
        return {
            "novelty": self.args.novelty, "env_id": self.env_id, "setting": self.args.setting, "seed": self.args.seed,
            "num_envs": self.args.num_envs, "checkpoint": str(self.checkpoint), "pre_steps": self.args.pre_steps,
            "adapt_steps": self.args.adapt_steps, "injected_at_step": injected,
            "detection_delay": None if event is None or injected is None else event["detected_at_step"] - injected,
            "false_detections": sum(1 for e in self.events if injected is None or e["detected_at_step"] < injected),
            "novelty_event": event,
            "pre_novelty_performance": pre_novelty_performance(pre) if len(pre) else None,
            "asymptotic_performance": asymptote,
            "real_steps_to_adapt": adaptive_efficiency(post, injected) if len(post) else None,
            "final_return": float(np.mean(post.returns[-FINAL_EPISODES:])) if len(post) else None,
            "policy_status": self.status, "episodes": self.episodes.to_json(), "wall_s": round(wall_s, 1),
            "exit_codes": exit_codes, **provenance(),
        }

    def plot(self, result: dict[str, Any]) -> Path:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        steps, returns = np.asarray(self.episodes.end_steps), np.asarray(self.episodes.returns)
        fig, ax = plt.subplots(figsize=(9, 4.5))
        ax.scatter(steps, returns, s=4, alpha=0.25, label="episode return")
        if len(returns) >= 10:
            ax.plot(steps[9:], moving_average(returns, 10), color="black", lw=1.2, label="10-episode moving average")
        if result["injected_at_step"] is not None:
            ax.axvline(result["injected_at_step"], color="red", ls="--", label="novelty injected")
        if result["detection_delay"] is not None:
            ax.axvline(result["injected_at_step"] + result["detection_delay"], color="orange", ls=":", label="novelty detected")
        ax.set(xlabel="real env steps (all copies)", ylabel="return", ylim=(-0.02, 1.02),
               title=f"{result['novelty']} over ROS 2: WorldCloner ({result['setting']} setting)")
        ax.legend(loc="lower left", fontsize=8)
        fig.tight_layout()
        path = self.out / PLOT_FILE
        fig.savefig(path, dpi=120)
        plt.close(fig)
        return path


def _relative(path: Path) -> Path:
    """``path`` relative to the working directory when inside it (results name no machine paths)."""
    try:
        return path.resolve().relative_to(Path.cwd())
    except ValueError:
        return path


def print_summary(result: dict[str, Any]) -> None:
    def fmt(value: Any, spec: str = "") -> str:
        return "n/a" if value is None else format(value, spec)

    print("[summary] -------------------------------------------------------------")
    print(f"[summary] {result['novelty']} over ROS 2, setting {result['setting']}, {result['num_envs']} env copies, {result['wall_s']} s wall")
    print(f"[summary] pre-novelty return      {fmt(result['pre_novelty_performance'], '.3f')}")
    print(f"[summary] detection delay         {fmt(result['detection_delay'])} env steps (false detections: {result['false_detections']})")
    print(f"[summary] real steps to adapt     {fmt(result['real_steps_to_adapt'])} (10-episode MA reaches 95% of the asymptote {fmt(result['asymptotic_performance'], '.3f')})")
    print(f"[summary] final return            {fmt(result['final_return'], '.3f')} (last {FINAL_EPISODES} episodes)")
    status = result["policy_status"]
    print(f"[summary] imagined steps          {status.get('imagined_steps')}, policy-update transitions {status.get('policy_update_transitions')}")
    print(f"[summary] node exit codes         {result['exit_codes']}")


def run(args: argparse.Namespace) -> int:
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    deadline = start + args.time_limit_s
    job = MainJob(args)
    event, failure = None, None
    try:
        job.start_nodes()
        job.pre_novelty(deadline)
        job.inject(deadline)
        event = job.detection(deadline)
        job.adaptation(deadline)
    except (RuntimeError, TimeoutError, KeyboardInterrupt) as error:
        failure = f"{type(error).__name__}: {error}"
        print(f"[run] stopped early: {failure}")
    finally:
        codes = job.stop_nodes()
    result = job.summary(event, time.monotonic() - start, codes)
    result["failure"] = failure
    (args.out / RESULTS_FILE).write_text(json.dumps(result, indent=2) + "\n")
    plot = job.plot(result)
    print_summary(result)
    print(f"[run] wrote {args.out / RESULTS_FILE} and {plot}")
    clean = all(code == 0 for code in codes.values())
    print(f"[run] shutdown {'clean: every node exited 0' if clean else 'NOT clean: ' + str(codes)}")
    return 0 if failure is None and clean else 1


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="run", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--novelty", choices=sorted(NOVELTIES), default=DEFAULT_NOVELTY, help=f"scenario (default {DEFAULT_NOVELTY})")
    parser.add_argument("--setting", choices=sorted(SETTINGS), default="paper", help="adaptation setting of policy_node (default paper: eta 0.6)")
    parser.add_argument("--checkpoint", type=Path, default=None, help="checkpoint directory (default: the shipped one for the novelty)")
    parser.add_argument("--num-envs", type=int, default=DEFAULT_NUM_ENVS, help=f"env copies in env_node (default {DEFAULT_NUM_ENVS})")
    parser.add_argument("--pre-steps", type=int, default=DEFAULT_PRE_STEPS, help=f"env steps before the injection (default {DEFAULT_PRE_STEPS})")
    parser.add_argument("--adapt-steps", type=int, default=DEFAULT_ADAPT_STEPS, help=f"env steps of adaptation after it (default {DEFAULT_ADAPT_STEPS})")
    parser.add_argument("--seed", type=int, default=0, help="env and policy seed")
    parser.add_argument("--time-limit-s", type=float, default=DEFAULT_TIME_LIMIT_S, help=f"stop and summarise after this long (default {DEFAULT_TIME_LIMIT_S:.0f})")
    parser.add_argument("--out", type=Path, default=Path("results/run"), help="results directory (default results/run)")
    args = parser.parse_args(argv)
    if args.num_envs < 1 or args.pre_steps < 0 or args.adapt_steps < 1:
        parser.error("--num-envs and --adapt-steps must be >= 1, --pre-steps >= 0")
    if args.checkpoint is None:
        args.checkpoint = shipped_checkpoint(args.novelty)
    args.checkpoint = _relative(args.checkpoint)
    shutil.rmtree(args.out / "checkpoint", ignore_errors=True)
    sys.exit(run(args))


if __name__ == "__main__":
    main()
