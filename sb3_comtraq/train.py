"""Meta-train the localization scheduler (``make train`` / ``comtraq train``).

Reads top to bottom: hyperparameters from the RL Zoo YAML (``zoo_configs/dqn.yml``, the same
file ``python -m rl_zoo3.train`` uses), one seed for everything, vectorised envs, SB3's DQN with
the task sampler, per-episode TensorBoard metrics, scenario evaluation keeping the best model,
checkpoints (model and replay buffer), a clean save on Ctrl-C or SIGTERM, and at the end a short
table of the new model against never-localize and periodic localization.

Run folders follow the RL Zoo layout, so ``python -m rl_zoo3.enjoy -f logs`` finds them::

    logs/dqn/ComTraQ-v0_<n>/ComTraQ-v0.zip       final model
    logs/dqn/ComTraQ-v0_<n>/best_model.zip        lowest mean MAE on scenario1 + scenario2
    logs/dqn/ComTraQ-v0_<n>/rl_model_<t>_steps.zip (+ replay buffer)  checkpoints
    logs/dqn/ComTraQ-v0_<n>/ComTraQ-v0/{config.yml,args.yml,command.txt}
    logs/dqn/ComTraQ-v0_<n>/tb/                   TensorBoard events
"""

from __future__ import annotations

import json
import re
import shutil
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from sb3_comtraq.registration import ENV_IDS

#: The repository's RL Zoo configs (next to the package in a source checkout).
DEFAULT_CONF = Path(__file__).resolve().parents[1] / "zoo_configs" / "dqn.yml"
POLICY_FOR_ENV = {"ComTraQ-v0": "comtraq", "ComTraQFull-v0": "dqn"}


@dataclass
class TrainArgs:
    """Arguments of a training run (also written to ``args.yml``)."""

    env: str = field(default="ComTraQ-v0", metadata={"help": 'environment id: ``ComTraQ-v0`` (the scheduler) or ``ComTraQFull-v0`` (vanilla DQN)'})
    conf_file: str = field(default=str(DEFAULT_CONF), metadata={"help": 'RL Zoo hyperparameter YAML keyed by env id'})
    n_timesteps: int = field(default=-1, metadata={"help": "override the YAML's ``n_timesteps`` (-1: keep)"})
    seed: int = field(default=0, metadata={"help": 'seed of the model, the envs and the task sampler'})
    vec_env: str = field(default="dummy", metadata={"help": '``dummy``, ``subproc`` or ``batched`` (one batched simulator, sb3_comtraq.make_comtraq_vec_env)'})
    vec_processes: int = field(default=1, metadata={"help": 'worker processes of ``--vec-env batched`` (1: in this process)'})
    log_folder: str = field(default="logs", metadata={"help": 'root of the run folders'})
    eval_freq: int = field(default=25_000, metadata={"help": 'evaluate on the scenarios every this many timesteps (<= 0: never)'})
    eval_episodes: int = field(default=5, metadata={"help": 'seeds per scenario in each evaluation'})
    save_freq: int = field(default=25_000, metadata={"help": 'checkpoint every this many timesteps (<= 0: never)'})
    resume: str = field(default="", metadata={"help": 'checkpoint ``.zip`` to continue from (its run folder is reused)'})
    progress: bool = field(default=True, metadata={"help": 'show a progress bar'})
    final_eval_seeds: int = field(default=20, metadata={"help": 'seeds per scenario in the closing comparison table (0: skip)'})
    export: str = field(default="", metadata={"help": 'copy the best model (with its config, seed and command) to this ``.zip`` path'})
    env_kwargs: dict[str, Any] = field(default_factory=dict, metadata={"help": "extra environment keyword arguments (override the YAML's ``env_kwargs``)"})
    hyperparams: dict[str, Any] = field(default_factory=dict, metadata={"help": "DQN hyperparameters overriding the YAML (precedence: YAML < these)"})


def load_hyperparams(conf_file: str | Path, env_id: str) -> dict[str, Any]:
    """The YAML section of ``env_id`` (RL Zoo format)."""
    path = Path(conf_file)
    if not path.is_file():
        raise FileNotFoundError(f"hyperparameter file {path} not found; pass --conf PATH (the repository's zoo_configs/dqn.yml)")
    with path.open() as f:
        conf = yaml.safe_load(f)
    if env_id not in conf:
        raise KeyError(f"{path} has no section for {env_id!r} (sections: {sorted(conf)})")
    return dict(conf[env_id])


def _new_run_dir(log_folder: str, env_id: str) -> Path:
    root = Path(log_folder) / "dqn"
    ids = [int(m.group(1)) for p in root.glob(f"{env_id}_*") if (m := re.fullmatch(rf"{re.escape(env_id)}_(\d+)", p.name))]
    run_dir = root / f"{env_id}_{max(ids, default=0) + 1}"
    run_dir.mkdir(parents=True)
    return run_dir


def _save_run_config(run_dir: Path, env_id: str, hyperparams: dict[str, Any], args: TrainArgs) -> None:
    params = run_dir / env_id
    params.mkdir(exist_ok=True)
    (params / "config.yml").write_text(yaml.dump(dict(sorted(hyperparams.items()))))
    args_dict = asdict(args)
    args_dict.update(algo="dqn", env_kwargs=hyperparams.get("env_kwargs", {}))
    (params / "args.yml").write_text(yaml.dump(dict(sorted(args_dict.items()))))
    (params / "command.txt").write_text(" ".join(getattr(sys, "orig_argv", sys.argv)))


def _split_hyperparams(hyperparams: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """(DQN kwargs, env kwargs, run settings) from one YAML section."""
    from rl_zoo3.utils import get_callback_list

    hp = dict(hyperparams)
    run = {"n_timesteps": int(float(hp.pop("n_timesteps"))), "n_envs": int(hp.pop("n_envs", 1)), "callbacks": get_callback_list(hp)}
    hp.pop("callback", None)
    env_kwargs = dict(hp.pop("env_kwargs", {}) or {})
    if isinstance(hp.get("policy_kwargs"), str):
        hp["policy_kwargs"] = eval(hp["policy_kwargs"])  # RL Zoo convention: a Python literal string
    if isinstance(hp.get("train_freq"), list):
        hp["train_freq"] = tuple(hp["train_freq"])
    return hp, env_kwargs, run


def train(args: TrainArgs) -> Path:
    """Run one training job; returns the run folder."""
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import CheckpointCallback, ProgressBarCallback
    from stable_baselines3.common.utils import set_random_seed

    import sb3_comtraq  # noqa: F401  (registers the envs)
    from sb3_comtraq.callbacks import EpisodeMetricsCallback, GracefulShutdownCallback, ScenarioEvalCallback, TaskSamplerCallback

    if args.env not in ENV_IDS:
        raise ValueError(f"unknown env {args.env!r}; choose one of {sorted(ENV_IDS)}")
    if args.vec_env not in ("dummy", "subproc", "batched"):
        raise ValueError(f"vec_env must be 'dummy', 'subproc' or 'batched', got {args.vec_env!r}")
    raw = {**load_hyperparams(args.conf_file, args.env), **args.hyperparams}
    dqn_kwargs, env_kwargs, run = _split_hyperparams(raw)
    env_kwargs.update(args.env_kwargs)
    n_timesteps = args.n_timesteps if args.n_timesteps > 0 else run["n_timesteps"]

    set_random_seed(args.seed)
    torch.set_num_threads(1)
    if args.resume:
        ckpt = Path(args.resume)
        if not ckpt.is_file() or ckpt.suffix != ".zip":
            raise FileNotFoundError(f"--resume {ckpt}: not a model .zip file")
        run_dir = ckpt.parent
    else:
        run_dir = _new_run_dir(args.log_folder, args.env)
    _save_run_config(run_dir, args.env, {**raw, "env_kwargs": env_kwargs}, args)

    env = _make_training_env(args, run["n_envs"], env_kwargs)
    if run["n_envs"] > 1 and dqn_kwargs.get("gradient_steps", 1) > 0:  # same gradient steps per transition as 1 env
        dqn_kwargs["gradient_steps"] = int(dqn_kwargs.get("gradient_steps", 1)) * run["n_envs"]
    tb_dir = str(run_dir / "tb")
    if args.resume:
        model = DQN.load(args.resume, env=env, tensorboard_log=tb_dir, device="cpu")
        buffer = ckpt.with_name(ckpt.name.replace("rl_model_", "rl_model_replay_buffer_").replace(".zip", ".pkl"))
        if buffer.is_file():
            model.load_replay_buffer(buffer)
        remaining = max(n_timesteps - model.num_timesteps, 0)
        print(f"resuming {ckpt} at {model.num_timesteps} timesteps; {remaining} to go")
    else:
        model = DQN(env=env, seed=args.seed, tensorboard_log=tb_dir, verbose=0, device="cpu", **dqn_kwargs)
        remaining = n_timesteps

    n_envs = run["n_envs"]
    eval_kwargs = {k: v for k, v in env_kwargs.items() if k != "task"}
    callbacks = list(run["callbacks"])
    for cls, make in ((GracefulShutdownCallback, GracefulShutdownCallback), (TaskSamplerCallback, lambda: TaskSamplerCallback(seed=args.seed)), (EpisodeMetricsCallback, EpisodeMetricsCallback)):
        if not any(isinstance(c, cls) for c in callbacks):  # the YAML may already name them
            callbacks.append(make())
    if args.save_freq > 0:
        callbacks.append(CheckpointCallback(max(args.save_freq // n_envs, 1), str(run_dir), "rl_model", save_replay_buffer=True))
    if args.eval_freq > 0:
        callbacks.append(ScenarioEvalCallback(max(args.eval_freq // n_envs, 1), n_eval_episodes=args.eval_episodes, best_model_save_path=str(run_dir), env_id=args.env, env_kwargs=eval_kwargs))
    if args.progress:
        callbacks.append(ProgressBarCallback())

    model_path = run_dir / f"{args.env}.zip"
    interrupted = False
    try:
        model.learn(remaining, callback=callbacks, reset_num_timesteps=not args.resume, tb_log_name="DQN")
    except KeyboardInterrupt:
        interrupted = True
        print(f"\ninterrupted at {model.num_timesteps} timesteps: saving")
    finally:
        model.save(model_path)
        model.save_replay_buffer(run_dir / "replay_buffer.pkl")
        env.close()
        print(f"model saved to {model_path}")
    if interrupted:
        raise SystemExit(130)

    best = run_dir / "best_model.zip"
    if not best.is_file():
        shutil.copy(model_path, best)
    if args.export:
        export_model(best, Path(args.export), run_dir, args)
    if args.final_eval_seeds > 0:
        print(comparison_table(best, args.env, args.final_eval_seeds, eval_kwargs))
    return run_dir


def _make_training_env(args: TrainArgs, n_envs: int, env_kwargs: dict[str, Any]):
    """The training VecEnv of ``--vec-env`` (``batched``: one simulator of ``n_envs`` episodes)."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    if args.vec_env == "batched":
        from sb3_comtraq.vec_env import make_comtraq_vec_env

        return VecMonitor(make_comtraq_vec_env(n_envs, env_id=args.env, seed=args.seed, n_processes=args.vec_processes, **env_kwargs))
    vec_cls = SubprocVecEnv if args.vec_env == "subproc" else DummyVecEnv
    return make_vec_env(args.env, n_envs=n_envs, seed=args.seed, vec_env_cls=vec_cls, env_kwargs=env_kwargs)


def export_model(best: Path, target: Path, run_dir: Path, args: TrainArgs) -> None:
    """Copy ``best`` to ``target`` with its config, seed and command beside it."""
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(best, target)
    meta = {
        "source_run": str(run_dir),
        "seed": args.seed,
        "command": " ".join(getattr(sys, "orig_argv", sys.argv)),
        "args": asdict(args),
        "config": yaml.safe_load((run_dir / args.env / "config.yml").read_text()),
    }
    target.with_suffix(".json").write_text(json.dumps(meta, indent=2, default=str))
    print(f"exported {best} -> {target}")


def comparison_table(model_path: Path, env_id: str, n_seeds: int, env_config: dict[str, Any]) -> str:
    """Mean metrics of the model vs ``passive`` and ``periodic`` on both scenarios."""
    from sb3_comtraq.evaluation import evaluate, summarize
    from sb3_comtraq.tasks import scenario

    noise = env_config.get("noise", "paper")
    noises = noise if isinstance(noise, (list, tuple)) else str(noise).split(",")
    config = {k: v for k, v in env_config.items() if k != "noise"}
    name = POLICY_FOR_ENV[env_id]
    episodes = evaluate(
        ["passive", "periodic", name],
        {s: scenario(s) for s in ("scenario1", "scenario2")},
        noises, n_seeds=n_seeds, env_config=config,
        policy_kwargs={name: {"model_path": str(model_path)}}, progress=False,
    )
    summary = summarize(episodes)
    cols = [c for c in summary.columns if c in ("policy", "scenario", "noise", "waypoints_followed_mean", "mae_mean", "goal_reached_pct_mean", "localizations_used_mean")]
    return f"\n{name} vs baselines ({n_seeds} seeds):\n" + summary[cols].to_string(index=False)
