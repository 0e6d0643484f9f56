"""asabench: adversarially robust RL benchmarks (ASA-PPO and baselines) on MuJoCo Playground."""

__version__ = "0.1.0"
