//! Streaming: the causal `stream` configuration of the MambaTalk blocks and the incremental
//! engine that carries their state across chunks (DESIGN §3-4).
//!
//! * [`frontend`]: causal audio features on an exact 30 fps grid.

pub mod frontend;
