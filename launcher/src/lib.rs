//! MicroHand launcher library (under construction in this commit).
