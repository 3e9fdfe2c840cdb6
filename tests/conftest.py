"""Test-session set-up shared by every test module."""

from __future__ import annotations

import signal


def pytest_configure(config):
    # A test run started as a background job of a non-interactive shell (`cmd &`, nohup scripts) inherits SIGINT
    # ignored, and Python then installs no KeyboardInterrupt handler, in this process or in the sem-sfm processes
    # the Ctrl-C tests start (an ignored signal stays ignored across exec). Those tests check what a user's
    # Ctrl-C does, so the run gets Python's default handler back (children then start with SIGINT's default).
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
