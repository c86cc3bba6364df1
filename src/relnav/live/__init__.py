"""``relnav live``: a MAVLink bridge between the autopilot (PX4, ArduPilot) and the streaming observer.

Modules (each imported only where used; importing this package is cheap):

* :mod:`.link` -- connections (``udpin:``, ``udpout:``, ``tcp:``, serial) with the generated dialect
  (:mod:`._dialect`: common + ``TARGET_ABSOLUTE``/``TARGET_RELATIVE``), signing, system filtering, reconnection;
* :mod:`.timesync` -- TIMESYNC answered and originated, the autopilot's clock offset and skew;
* :mod:`.convert` -- the frame conversions of what is read (detections) and what is sent (per autopilot);
* :mod:`.record` -- the flight record (``--log FILE.tlog``) and the observer inputs it carries (read back by
  :mod:`relnav.logs.tlog` for ``relnav estimate FILE.tlog``);
* :mod:`.bridge` -- the running bridge; :mod:`.camera` -- the camera process; :mod:`.view` -- the foxglove
  live view; :mod:`.command` -- the ``live`` and ``sim-vehicle`` parsers; :mod:`.emulator` -- the vehicle
  emulator of ``relnav sim-vehicle``.

See docs/live.md.
"""
