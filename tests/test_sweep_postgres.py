"""Sweeps on a real PostgreSQL server: workers started together on a fresh database join one
study, and the best trial's hyperparameters retrain. Marked ``postgres``; ``.ci/run`` starts a
local server and sets ``COMTRAQ_TEST_POSTGRES_URL``. Under CI (``CI=true``) a missing server
fails the test instead of skipping it."""

import multiprocessing as mp
import os
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
import yaml
from cli_flags import FAST_TRAIN

ROOT = Path(__file__).resolve().parents[1]
URL = os.environ.get("COMTRAQ_TEST_POSTGRES_URL", "")
FAST_ZOO = "--env-kwargs n_particles:100 horizon:5 noise:\"'paper'\""

pytestmark = pytest.mark.postgres


@pytest.fixture
def fresh_database():
    """A new, empty database on the server (its URL); dropped afterwards."""
    if not URL:
        if os.environ.get("CI") == "true":
            pytest.fail("COMTRAQ_TEST_POSTGRES_URL is not set: .ci/run could not start PostgreSQL")
        pytest.skip("no PostgreSQL server (set COMTRAQ_TEST_POSTGRES_URL, as .ci/run does)")
    import psycopg
    from sqlalchemy.engine import make_url

    name = f"comtraq_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(URL, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    yield make_url(URL).set(database=name).render_as_string(hide_password=False)
    with psycopg.connect(URL, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _create(url, barrier):
    from sb3_comtraq.sweep import create_study

    barrier.wait()
    create_study(url, "race")


def test_creators_racing_on_a_fresh_database_all_succeed(fresh_database):
    import optuna

    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(4)
    procs = [ctx.Process(target=_create, args=(fresh_database, barrier)) for _ in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0, 0, 0]
    assert [s.study_name for s in optuna.get_all_study_summaries(fresh_database)] == ["race"]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT)
    return env


def test_two_workers_share_one_study_and_the_best_trial_retrains(fresh_database, tmp_path):
    import optuna

    worker = [
        sys.executable,
        "-m",
        "sb3_comtraq.cli",
        "sweep",
        "--storage",
        fresh_database,
        "--study-name",
        "shared",
        "--n-trials",
        "1",
        "-n",
        "300",
        "--n-evaluations",
        "1",
        "--eval-episodes",
        "1",
        "--sampler",
        "random",
        "--pruner",
        "none",
        "-f",
        str(tmp_path / "sweep"),
        "--zoo-args",
        FAST_ZOO,
    ]
    procs = [
        subprocess.Popen(
            worker + ["--seed", str(s)],
            cwd=ROOT,
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for s in (1, 2)
    ]
    outs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(o[-3000:] for o in outs)
    study = optuna.load_study(study_name="shared", storage=fresh_database)
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(complete) == 2
    best = study.best_trial
    train = [
        sys.executable,
        "-m",
        "sb3_comtraq.cli",
        "train",
        "--storage",
        fresh_database,
        "--study-name",
        "shared",
        "--trial-id",
        str(best.number),
        "-n",
        "200",
        "-f",
        str(tmp_path / "logs"),
        *FAST_TRAIN,
    ]
    out = subprocess.run(train, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    config = yaml.safe_load((tmp_path / "logs" / "dqn" / "ComTraQ-v1_1" / "ComTraQ-v1" / "config.yml").read_text())
    assert config["gamma"] == pytest.approx(1 - best.params["one_minus_gamma"])
    assert config["learning_rate"] == pytest.approx(best.params["learning_rate"])
