//! Integration tests (cli_kinematics), filled in by the work on it.
