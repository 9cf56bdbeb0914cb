"""Armada gateway: owns each arm's realtime push and republishes it on Zenoh."""
