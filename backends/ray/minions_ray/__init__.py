"""minions backend: functions as Ray actors."""
