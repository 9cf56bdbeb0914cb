"""The running system on 127.0.0.1, for the tests and the benchmarks alike.

What both ``tests/`` and ``benchmarks/`` use: the process runner (``processes``), the stack
builders (``stack``: every program its own process; ``threads``: the gateway and the fleet
service in threads of the test), a scenario's results and figures (``results``), faults the
simulator cannot make (``hostile``), the config writer (``configs``), the wait helper
(``waiting``), each service's configs and clients (``gateway``, ``fleet``,
``alertmanager``), the datagram strategies (``strategies``) and the reliability scenarios
(``reliability/``), which the CI tests run at a small size and ``benchmarks/reliability/``
at full size.

It imports nothing of ``tests`` (import-linter holds it), and it does not ship in the wheel.
"""
