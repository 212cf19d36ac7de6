//! Integration tests (pipeline), filled in by the work on it.
