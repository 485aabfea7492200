"""Servo controller: replay string-actuated designs on Dynamixel servos (protocol 2.0).

Never imported by the core package. Modules, in the order data flows:

- :mod:`.rig`: rig description (TOML) -> frozen, validated dataclasses;
- :mod:`.design`: the string actuation of a finished design (``RESULT_DIR/design.json``);
- :mod:`.mapping`: string length -> goal ticks, and the limit check before anything moves;
- :mod:`.trajectory`: keyframes and bounded-speed/acceleration interpolation;
- :mod:`.bus`: checked servo access through dynamixel-sdk, the goal guard, the dry-run bus;
- :mod:`.controller`: scan, calibrate, play; torque off however playback ends;
- :mod:`.emulator`: a protocol 2.0 bus of X-series servos on a pseudo-terminal, for tests;
- :mod:`.cli`: ``servo scan|calibrate|play``.

dynamixel-sdk is imported only by :class:`.bus.DynamixelBus`, when a real bus is opened.
"""
