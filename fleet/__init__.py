"""Fleet service: watches every arm over Zenoh, raises and clears alarms.

Read top to bottom: ``errors`` and ``config``; ``trend`` and ``conditions`` (what each alarm
kind is about); ``rules`` (the ``AlarmEngine``, pure logic); ``journal`` (SQLite); then the
I/O: ``service``, ``metrics``, ``alertmanager``, ``cli``. ``docs/fleet.md`` is the reference.
"""
