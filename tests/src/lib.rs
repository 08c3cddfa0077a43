//! navheads-tests: end-to-end tests of the whole loop — the server with a real tiny model, the
//! controller's navigator and the simulator's robot — over real HTTP on loopback.
//!
//! The helpers the tests share:
//! - [`server`]: a server on a free loopback port, waited on until ready; the tiny model that
//!   answers `stop`; a detector that must fire.
//! - [`world`]: the evaluation terrain and a start pose with a clear way ahead; the simulated robot.
//! - [`drive`]: the robot runtime's episode runner on the simulated robot, driving the pursuit
//!   actor on simulated time, every tick recorded.
//! - [`fleet`]: Redis, HAProxy with `deploy/haproxy.cfg` and `navheads serve` replicas as real
//!   processes on loopback, stopped by their PIDs.

pub mod drive;
pub mod fleet;
pub mod server;
pub mod world;

pub use drive::{Drive, Sample};
pub use server::HarnessError;
