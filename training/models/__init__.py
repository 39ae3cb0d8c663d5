"""Networks of the toolchain (plain torch)."""
