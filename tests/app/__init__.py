"""Tests of the command-line application (configs, environments, rendering)."""
