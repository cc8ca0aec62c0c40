//! Helpers for the end-to-end tests: finding the binaries, temporary rigs, processes.
