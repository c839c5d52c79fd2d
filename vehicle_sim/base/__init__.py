"""Infrastructure every process uses: errors, argument types, sockets, waits, interrupts.
Imports nothing else of the project."""
