//! Methods run on the simulator.
