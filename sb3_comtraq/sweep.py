"""``comtraq sweep``: RL Zoo's Optuna hyperparameter search with workers that join one study.

The storage is a journal file (``*.log``, one file system) or any SQLAlchemy database URL
Optuna accepts (``postgresql://user:pass@host/db`` with ``pip install 'sb3_comtraq[postgres]'``,
``sqlite:///sweep.db``): N workers on N machines run the same command against one database.

Workers started together on a fresh database would race to create Optuna's tables (one fails
with ``UniqueViolation``). So the study is created once, ``comtraq sweep --create`` (``make
sweep-init``), and every worker also creates-or-loads it with a retry before RL Zoo starts.
"""

from __future__ import annotations

import argparse
import random
import shlex
import subprocess
import sys
import time
from importlib import resources
from pathlib import Path
from typing import Any, Literal

__all__ = ["add_sweep_parser", "create_study", "open_storage", "worker_command"]

#: RL Zoo's ``-optimize`` maximises the mean evaluation return.
DIRECTION: Literal["maximize"] = "maximize"


def open_storage(storage: str) -> Any:
    """An Optuna storage for ``storage``: a ``JournalStorage`` for a ``.log`` file, else the
    database URL itself (Optuna builds an ``RDBStorage``)."""
    import optuna
    from optuna.storages.journal import JournalFileBackend

    if not storage:
        raise ValueError("--storage is empty; give a database URL or a journal .log file")
    if storage.endswith(".log"):
        Path(storage).parent.mkdir(parents=True, exist_ok=True)
        return optuna.storages.JournalStorage(JournalFileBackend(storage))
    if "://" not in storage:
        raise ValueError(
            f"--storage {storage!r}: expected a database URL (postgresql://..., sqlite:///...) or a .log file"
        )
    return storage


def create_study(storage: str, study_name: str, attempts: int = 8) -> Any:
    """Create the study (and, in a fresh database, Optuna's tables) or load it if it exists.

    Concurrent creators on a fresh database collide while the tables are made; each collision
    is retried after a short random wait.

    :param attempts: tries before the last database error is raised
    """
    import optuna
    from sqlalchemy.exc import DBAPIError

    if not study_name:
        raise ValueError("--study-name is empty")
    for attempt in range(attempts):
        try:
            return optuna.create_study(
                storage=open_storage(storage), study_name=study_name, direction=DIRECTION, load_if_exists=True
            )
        except DBAPIError:
            if attempt == attempts - 1:
                raise
            time.sleep(0.2 + random.random() * (attempt + 1))
    raise AssertionError("unreachable")


def packaged_conf() -> str:
    """Path of the packaged ``zoo_configs/dqn.yml`` on disk (RL Zoo reads a file)."""
    return str(resources.files("sb3_comtraq").joinpath("zoo_configs", "dqn.yml"))


def worker_command(
    storage: str,
    study_name: str,
    *,
    n_trials: int,
    n_timesteps: int,
    seed: int,
    env: str = "ComTraQ-v1",
    conf_file: str = "",
    log_folder: str = "logs/sweep",
    sampler: str = "tpe",
    pruner: str = "median",
    n_evaluations: int | None = None,
    eval_episodes: int | None = None,
    zoo_args: list[str] | None = None,
) -> list[str]:
    """The ``python -m rl_zoo3.train -optimize`` command line of one worker."""
    cmd = [
        sys.executable,
        "-m",
        "rl_zoo3.train",
        "--algo",
        "dqn",
        "--env",
        env,
        "--gym-packages",
        "sb3_comtraq",
        "-conf",
        conf_file or packaged_conf(),
        "-optimize",
        "--n-trials",
        str(n_trials),
        "-n",
        str(n_timesteps),
        "--storage",
        storage,
        "--study-name",
        study_name,
        "--sampler",
        sampler,
        "--pruner",
        pruner,
        "-f",
        log_folder,
        "--no-optim-plots",
        "--seed",
        str(seed),
    ]
    if n_evaluations is not None:
        cmd += ["--n-evaluations", str(n_evaluations)]
    if eval_episodes is not None:
        cmd += ["--eval-episodes", str(eval_episodes)]
    return cmd + list(zoo_args or [])


def add_sweep_parser(sub) -> None:
    """``comtraq sweep`` on the console command's sub-parsers."""
    p = sub.add_parser(
        "sweep", help="Optuna sweep worker (RL Zoo -optimize) joining one study; --create makes the study first"
    )
    p.add_argument(
        "--storage", required=True, help="database URL (postgresql://user:pass@host/db) or journal .log file"
    )
    p.add_argument("--study-name", required=True, help="study all workers join")
    p.add_argument("--create", action="store_true", help="only create the study (and the database tables), then exit")
    p.add_argument("--n-trials", type=int, default=10, help="trials this worker runs (default: 10)")
    p.add_argument("--n-timesteps", "-n", type=int, default=20_000, help="timesteps per trial (default: 20000)")
    p.add_argument("--seed", type=int, default=None, help="this worker's seed (default: random, so workers differ)")
    p.add_argument("--env", default="ComTraQ-v1", help="environment id (default: ComTraQ-v1)")
    p.add_argument("--conf-file", "-conf", default="", help="RL Zoo YAML (default: the packaged zoo_configs/dqn.yml)")
    p.add_argument("--log-folder", "-f", default="logs/sweep", help="RL Zoo log folder (default: logs/sweep)")
    p.add_argument("--sampler", default="tpe", choices=["tpe", "random", "skopt"], help="Optuna sampler (default: tpe)")
    p.add_argument(
        "--pruner", default="median", choices=["halving", "median", "none"], help="Optuna pruner (default: median)"
    )
    p.add_argument("--n-evaluations", type=int, default=None, help="evaluations per trial (RL Zoo's default otherwise)")
    p.add_argument(
        "--eval-episodes", type=int, default=None, help="episodes per evaluation (RL Zoo's default otherwise)"
    )
    p.add_argument(
        "--zoo-args",
        default="",
        help='further rl_zoo3.train arguments, one string, e.g. "--env-kwargs n_particles:100"',
    )
    p.set_defaults(func=_run_sweep)


def _run_sweep(args: argparse.Namespace) -> int:
    for name in ("n_trials", "n_timesteps"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.conf_file and not Path(args.conf_file).is_file():
        raise FileNotFoundError(f"--conf-file {args.conf_file} not found")
    study = create_study(args.storage, args.study_name)
    print(f"study {study.study_name!r} in {args.storage}: {len(study.trials)} trials so far")
    if args.create:
        return 0
    seed = args.seed if args.seed is not None else random.SystemRandom().randrange(2**31)
    cmd = worker_command(
        args.storage,
        args.study_name,
        n_trials=args.n_trials,
        n_timesteps=args.n_timesteps,
        seed=seed,
        env=args.env,
        conf_file=args.conf_file,
        log_folder=args.log_folder,
        sampler=args.sampler,
        pruner=args.pruner,
        n_evaluations=args.n_evaluations,
        eval_episodes=args.eval_episodes,
        zoo_args=shlex.split(args.zoo_args),
    )
    print("running", shlex.join(cmd), flush=True)
    return subprocess.run(cmd, check=False).returncode
