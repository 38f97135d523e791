"""Emulators of real controllers: the other end of the wire (the RAPID socket server, Marlin firmware on a
pseudo-terminal), run as standalone processes or in a thread of a test. They import nothing of the project
but their shared command-line harness, so that what they speak is the protocol, not our code."""
