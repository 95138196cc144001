"""``python -m quadfleet.cli`` runs the ``quadfleet`` command."""

from quadfleet.cli.main import entry

entry()
