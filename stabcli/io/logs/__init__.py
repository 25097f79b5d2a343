"""Control logs: the pilot's commands read from CSV files, MCAP files, ROS bags and flight-controller logs.

Modules, each importing only those listed before it:

* :mod:`~stabcli.io.logs.messages`: pieces of the one-line error messages
  (an unreadable file, a quoted value, a time in seconds).
* :mod:`~stabcli.io.logs.stream`: a log that is not a regular file (a FIFO,
  a pipe, ``/dev/stdin``), read once: its first bytes looked at, then parsed.
* :mod:`~stabcli.io.logs.series`: :class:`~stabcli.io.logs.series.ControlSeries`,
  the commands as a zero-order hold over integer-microsecond times; no file parsing.
* :mod:`~stabcli.io.logs.mapping`: the mapping language (which column or
  message field, scaled how, gives each command and the time), and
  :func:`~stabcli.io.logs.mapping.check_map_spec`, a whole ``--map`` spec's
  syntax checked without a log.
* :mod:`~stabcli.io.logs.padding`: where a binary log's records end, found
  from the end of the file (the zero, 0xFF or random padding after them is
  never given to a decoder).
* :mod:`~stabcli.io.logs.csvlog`: the CSV parser, columns chosen by a mapping.
* :mod:`~stabcli.io.logs.roscollect`: ROS messages (message objects or JSON)
  mapped to commands and timed, what the MCAP and bag readers share.
* :mod:`~stabcli.io.logs.mcaplog`, :mod:`~stabcli.io.logs.rosbag`: the MCAP
  reader (with the bounded decoding of chunks) and the ROS 1 bag and ROS 2
  bag reader (optional packages, imported when a log of that format is read).
* :mod:`~stabcli.io.logs.ros`: :func:`~stabcli.io.logs.ros.read_ros_log`,
  which reads a ROS log of either kind.
* :mod:`~stabcli.io.logs.flightlog`: what the flight-controller readers share
  (topics with default mappings, mapping columns, boot clocks and the samples
  whose time is far outside the log, quiet libraries). Every reader's result
  carries ``complete`` (False: the log was cut short and read up to its last
  whole record), ``padding_bytes`` and ``dropped_bad_times`` in its ``extra``.
* :mod:`~stabcli.io.logs.blackbox`, :mod:`~stabcli.io.logs.ulog`,
  :mod:`~stabcli.io.logs.dataflash`, :mod:`~stabcli.io.logs.edgetx`: Betaflight/INAV
  blackbox (binary with ``telemetry-parser``, or ``blackbox_decode`` CSV), PX4 ULog
  (``pyulog``), ArduPilot dataflash (``pymavlink``) and EdgeTX/OpenTX radio logs;
  the libraries are imported when a log of that format is read.
  :mod:`~stabcli.io.logs.sticks`: the throttle centred on its hover point, and
  the take-off time (after flightlog, before blackbox).
* :mod:`~stabcli.io.logs.reader`: :func:`~stabcli.io.logs.reader.detect_format`
  and :func:`~stabcli.io.logs.reader.read_controls`, which reads a log of any
  of these formats.

This file imports nothing, so that importing one module does not import the others.
"""
