//! Integration tests (cli_config), filled in by the work on it.
