import sys

from sb3_comtraq import Task, scenario
from sb3_comtraq.evaluation import evaluate
from sb3_comtraq.generators import generate

if __name__ == "__main__":
    tasks = {"short": Task(generate("smooth", 50, seed=3), budget=4, name="short"), "scenario1": scenario("scenario1")}
    ep = evaluate(
        ["passive", "periodic", "threshold", "oracle", "random", "comtraq", "dqn"],
        tasks,
        ["paper", "turning"],
        n_seeds=4,
        seed_offset=3,
        n_workers=2,
        env_kwargs={"n_particles": 200},
        policy_kwargs={"threshold": {"threshold_m": 0.08}},
        progress=False,
    )
    ep.to_csv(sys.argv[1], index=False)
