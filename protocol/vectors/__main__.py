"""python -m protocol.vectors: write the golden vectors from the reference code."""

from protocol.vectors import FILES, HERE, write

write()
print(f"wrote {', '.join(FILES)} to {HERE}")
