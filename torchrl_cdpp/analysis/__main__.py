"""``python -m torchrl_cdpp.analysis``: :func:`torchrl_cdpp.analysis.cli.main`."""

from torchrl_cdpp.analysis.cli import main

if __name__ == "__main__":
    main()
