//! One module per subcommand: its arguments and what it runs.

pub(crate) mod bench;
pub(crate) mod common;
pub(crate) mod eval;
pub(crate) mod map;
pub(crate) mod piles;
pub(crate) mod policy_serve;
pub(crate) mod processes;
pub(crate) mod replay_serve;
pub(crate) mod robot;
pub(crate) mod train;
