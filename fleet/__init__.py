"""Fleet service: watches every arm over Zenoh, raises and clears alarms."""
