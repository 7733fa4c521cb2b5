//! Configuration, with no wire format in it: what one session's agent runs with ([`agent`])
//! and what the server process runs with ([`server`]). Each type validates itself and names
//! the offending key.

pub mod agent;
pub mod server;

pub use agent::*;
pub use server::*;
