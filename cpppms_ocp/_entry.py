"""The ``cpppms`` command's entry point: Ctrl-C answered from the first instant.

Until :func:`cpppms_ocp.cli.main` takes over (its handler keeps the interrupt
through solver calls), a SIGINT during the start-up imports ends the command with
``cpppms: interrupted`` and exit code 130, not a traceback.
"""

import os
import signal
import sys


def _starting(signum, frame):
    os.write(2, b"cpppms: interrupted\n")
    os._exit(130)


def main() -> int:
    """Run ``cpppms`` (the console script)."""
    previous = signal.signal(signal.SIGINT, _starting)
    from cpppms_ocp import interrupts
    from cpppms_ocp.cli import main as cli_main

    signal.signal(signal.SIGINT, previous)
    try:
        interrupts.install()
        code = cli_main()
    except KeyboardInterrupt:  # one that landed outside the command's own handling
        os.write(2, b"cpppms: interrupted\n")
        interrupts.exit_interrupted(130)
    if code == 130 and interrupts.interrupted():
        # an interrupted command ends here, without the interpreter's finalisation
        interrupts.exit_interrupted(130)
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
