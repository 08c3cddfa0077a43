//! What a robot's surroundings add to the episode loop (`crate::runner`) beyond the [`Robot`]
//! trait: inputs that can go stale (a real robot's topics), the wait for the next tick (a real
//! clock, or simulated time), a zero command outside a tick, and where the episode's state and
//! costmap are published. [`Simulated`] is the station of a simulator.

use std::sync::atomic::AtomicBool;
use std::thread;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Point3};

use crate::clock::{Clock, ManualClock};
use crate::costmap::Costmap;
use crate::kinematics::Twist;
use crate::navigator::Navigator;
use crate::robot::{CameraFrame, Robot};
use crate::runner::Tick;

/// A robot with what the episode loop needs around it.
pub trait Station: Robot {
    /// The names [`Station::stale`] can give, each once: the hold counters start at zero for each.
    fn watched(&self) -> Vec<&'static str> {
        Vec::new()
    }

    /// The first watched input that is stale now, by name, if any: the robot holds zero until it
    /// is back.
    fn stale(&self) -> Option<&'static str> {
        None
    }

    /// What the robot waits for, in words (the topic, and what could be meant), while an input is
    /// stale: the error of a start that timed out quotes it. None: nothing to add to the input's
    /// name.
    fn waiting_for(&self) -> Option<String> {
        None
    }

    /// Commands zero at once, outside a tick: while the episode waits to start, and at its end.
    fn command_zero(&mut self);

    /// Returns at `deadline` on the episode's clock, or earlier once `stop` is set. `idle`: the
    /// tick before only held zero (waiting for the planner, or a hold), so running it faster than
    /// real time would change nothing.
    fn wait_until(&mut self, deadline: Duration, idle: bool, stop: &AtomicBool);

    /// Publishes the state after `tick` (see [`crate::runner::Status`]).
    fn publish(&mut self, _tick: &Tick, _nav: &Navigator) {}

    /// Publishes the costmap, every `RunOptions::costmap_period`.
    fn publish_costmap(&mut self, _costmap: &Costmap) {}
}

/// A borrowed station serves like the station itself, so a wrapper (the recorder) can hold it
/// while its owner keeps it.
impl<S: Station + ?Sized> Station for &mut S {
    fn watched(&self) -> Vec<&'static str> {
        (**self).watched()
    }

    fn stale(&self) -> Option<&'static str> {
        (**self).stale()
    }

    fn waiting_for(&self) -> Option<String> {
        (**self).waiting_for()
    }

    fn command_zero(&mut self) {
        (**self).command_zero()
    }

    fn wait_until(&mut self, deadline: Duration, idle: bool, stop: &AtomicBool) {
        (**self).wait_until(deadline, idle, stop)
    }

    fn publish(&mut self, tick: &Tick, nav: &Navigator) {
        (**self).publish(tick, nav)
    }

    fn publish_costmap(&mut self, costmap: &Costmap) {
        (**self).publish_costmap(costmap)
    }
}

/// How long a tick that only held takes on the wall clock, in a simulation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IdlePace {
    /// The rest of the control period: while the robot waits for the server, simulated time runs
    /// at the wall clock's pace, so it shows how long the robot really waited.
    RealTime,
    /// A short pause, so the loop does not starve the server's threads; simulated time still moves
    /// a whole period per tick.
    Pause(Duration),
}

/// A simulator as a station: its time is a [`ManualClock`] that every wait moves to the deadline,
/// nothing goes stale and nothing is published. Driving runs as fast as the simulator goes; a tick
/// that only held takes wall time by its [`IdlePace`].
pub struct Simulated<R> {
    robot: R,
    clock: ManualClock,
    idle: IdlePace,
    /// When the current tick began on the wall clock.
    woke: Instant,
}

impl<R: Robot> Simulated<R> {
    /// `robot` on `clock` (share it with the runner: it is the episode's time).
    pub fn new(robot: R, clock: ManualClock, idle: IdlePace) -> Self {
        Self {
            robot,
            clock,
            idle,
            woke: Instant::now(),
        }
    }

    /// The simulated robot.
    pub fn robot(&self) -> &R {
        &self.robot
    }

    /// The simulated robot, for calls of its own.
    pub fn robot_mut(&mut self) -> &mut R {
        &mut self.robot
    }
}

impl<R: Robot> Robot for Simulated<R> {
    type Error = R::Error;

    fn odometry(&mut self) -> Result<Isometry3<f64>, R::Error> {
        self.robot.odometry()
    }

    fn lidar(&mut self, points: &mut Vec<Point3<f32>>) -> Result<(), R::Error> {
        self.robot.lidar(points)
    }

    fn camera(&mut self) -> Result<CameraFrame, R::Error> {
        self.robot.camera()
    }

    fn apply(&mut self, cmd: Twist, dt: f64) -> Result<(), R::Error> {
        self.robot.apply(cmd, dt)
    }
}

impl<R: Robot> Station for Simulated<R> {
    /// A simulated robot moves only inside [`Robot::apply`]: between ticks it stands still.
    fn command_zero(&mut self) {}

    fn wait_until(&mut self, deadline: Duration, idle: bool, _stop: &AtomicBool) {
        let period = deadline.saturating_sub(self.clock.now());
        if idle {
            thread::sleep(match self.idle {
                IdlePace::RealTime => period.saturating_sub(self.woke.elapsed()),
                IdlePace::Pause(pause) => pause,
            });
        }
        self.clock.advance(period);
        self.woke = Instant::now();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::convert::Infallible;

    struct Still;

    impl Robot for Still {
        type Error = Infallible;
        fn odometry(&mut self) -> Result<Isometry3<f64>, Infallible> {
            Ok(Isometry3::identity())
        }
        fn lidar(&mut self, points: &mut Vec<Point3<f32>>) -> Result<(), Infallible> {
            points.clear();
            Ok(())
        }
        fn camera(&mut self) -> Result<CameraFrame, Infallible> {
            Ok(CameraFrame {
                width: 1,
                height: 1,
                rgb: vec![0; 3],
            })
        }
        fn apply(&mut self, _cmd: Twist, _dt: f64) -> Result<(), Infallible> {
            Ok(())
        }
    }

    #[test]
    fn simulated_time_moves_to_each_deadline_and_idle_ticks_take_wall_time() {
        let clock = ManualClock::new();
        let pause = Duration::from_millis(20);
        let mut sim = Simulated::new(Still, clock.clone(), IdlePace::Pause(pause));
        let never = AtomicBool::new(false);
        let started = Instant::now();
        sim.wait_until(Duration::from_secs(3600), false, &never);
        assert_eq!(clock.now(), Duration::from_secs(3600));
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "a busy tick does not sleep"
        );
        let started = Instant::now();
        sim.wait_until(Duration::from_secs(3601), true, &never);
        assert_eq!(clock.now(), Duration::from_secs(3601));
        assert!(started.elapsed() >= pause, "an idle tick pauses");
        // A deadline already passed leaves the clock where it is.
        sim.wait_until(Duration::from_secs(10), false, &never);
        assert_eq!(clock.now(), Duration::from_secs(3601));
        assert!(sim.stale().is_none() && sim.watched().is_empty());
    }
}
