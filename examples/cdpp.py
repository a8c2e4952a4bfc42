"""Train CDPP (or a baseline) on a DM Control or Gymnasium task.

    python examples/cdpp.py env=cheetah-run
    python examples/cdpp.py env=Hopper-v5 algo=ddpg collector.total_frames=20000
    python examples/cdpp.py resume=outputs/<date>/<run>
    python examples/cdpp.py -m algo.eta=0.15,0.05,0.005,0.0005 seed=0,1,2

Every key is documented in conf/, torchrl_cdpp/app/config.py and torchrl_cdpp/app/algorithms/.
"""

import sys

try:  # Ctrl-C in the seconds the imports take: the one line the rest of the start-up prints
    import hydra

    from torchrl_cdpp.app.cli import run_hydra
    from torchrl_cdpp.app.hydra_store import register_configs
    from torchrl_cdpp.app.launch import main as launch
except KeyboardInterrupt:  # cli.INTERRUPTED_STARTING, spelt out: importing it imports torch
    print("error: interrupted (SIGINT) while starting; nothing was written", file=sys.stderr)
    sys.exit(2)

register_configs()


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg) -> None:
    launch(cfg)


if __name__ == "__main__":
    run_hydra(main)  # a bad command line: one error line, exit 2
