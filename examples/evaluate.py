"""Score a checkpoint over deterministic episodes, and optionally write an MP4 of one.

python examples/evaluate.py checkpoint=outputs/<date>/<run>/checkpoints/last.pt
python examples/evaluate.py checkpoint=... episodes=10 video=true
"""

import sys

try:  # Ctrl-C in the seconds the imports take: the one line the rest of the start-up prints
    import hydra

    from torchrl_cdpp.app.cli import run_hydra
    from torchrl_cdpp.app.evaluation import main as evaluate_main
    from torchrl_cdpp.app.hydra_store import register_configs
except KeyboardInterrupt:  # cli.INTERRUPTED_STARTING, spelt out: importing it imports torch
    print("error: interrupted (SIGINT) while starting; nothing was written", file=sys.stderr)
    sys.exit(2)

register_configs()


@hydra.main(config_path="../conf", config_name="evaluate", version_base="1.3")
def main(cfg) -> None:
    evaluate_main(cfg)


if __name__ == "__main__":
    run_hydra(main)  # a bad command line: one error line, exit 2
