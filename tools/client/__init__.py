"""Python client of the m2tok policy daemon (iceoryx2 shared memory, ctypes messages)."""
