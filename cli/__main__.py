"""``python -m quadfleet.cli`` runs the ``quadfleet`` command."""

from quadfleet.cli.entry import entry

entry()
