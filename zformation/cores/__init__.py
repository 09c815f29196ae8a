"""The world and the robot as pure state machines (no Zenoh, no clock of their own): what
the processes run in their Zenoh shells and the batch simulation runs on a memory bus."""
