"""The wire: what crosses a process boundary (the MAVLink codec of the SITL links, the
vessel modes as HEARTBEAT carries them, MAVLink 2 signing, injected link faults)."""
