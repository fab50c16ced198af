//! Streaming: the causal `stream` configuration of the MambaTalk blocks and the incremental
//! engine that carries their state across chunks (docs/MODEL.md, "The `stream` configuration").
//!
//! * [`frontend`]: causal audio features on an exact 30 fps grid.
//! * [`session`]: the stream model and the per-client incremental engine, batched across
//!   sessions.

pub mod frontend;
pub mod session;
