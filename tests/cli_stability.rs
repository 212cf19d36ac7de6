//! Integration tests (cli_stability), filled in by the work on it.
