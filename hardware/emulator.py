#!/usr/bin/env python3
"""Launcher of the Dynamixel protocol 2.0 emulator (code in characterdesign.hardware.emulator).

    python hardware/emulator.py [--ids 1,2,3,4,5] [--positions ...] [--fault JSON] [-v]

Prints the pseudo-terminal path to open (e.g. /dev/pts/3) on the first line, then reads JSON
control commands from stdin, one per line; see `python hardware/emulator.py --help`.
"""

import sys

from characterdesign.hardware.emulator import main

if __name__ == "__main__":
    sys.exit(main())
