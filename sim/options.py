"""Command-line options shared by the commands that collect simulated training data
(``bucketfill sim collect``, ``bucketfill demo``, ``bucketfill experiment closed-loop`` and
``flywheel``); click only, so a command group imports it without the simulator."""

from __future__ import annotations

import click

boundary_share_option = click.option(
    "--boundary-share", type=float, default=0.0, show_default=True,
    help="Share of the collected training scoops on the scoop box's faces, edges and corners "
    "instead of uniformly inside it (ExplorationSettings.boundary_share; 0: all uniform).")
"""``--boundary-share`` (default 0, ``ExplorationSettings.boundary_share``'s default)."""

focus_share_option = click.option(
    "--focus-share", type=float, default=0.1, show_default=True,
    help="Share of the collected training trials that scoop straight after a penetration in "
    "the deepest fifth of the depth range, instead of in their depth x drag-steps stratum "
    "(ExplorationSettings.focus_share; 0: none).")
"""``--focus-share`` (default 0.1, ``ExplorationSettings.focus_share``'s default, which a test
holds it to: this module stays click only)."""
