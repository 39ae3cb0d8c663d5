"""Offline training toolchain (torch only here, as the "train" extra); never imported by service."""
