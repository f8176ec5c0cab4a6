//! The suction gripper behind a trait: the paper's small serial device (an
//! Arduino switching the vacuum on at `g` and off at `s`, 9600 baud), and an
//! in-memory one for dry runs and tests.

use std::io::Write;
use std::time::Duration;

use serde::Serialize;

use crate::error::{Result, RobotError};

/// What the controller last made of the suction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SuctionState {
    On,
    Off,
    /// A command could not be confirmed sent (the device may be either).
    Unknown,
}

/// A suction gripper. Calls block until the command is on the wire.
pub trait Suction {
    fn on(&mut self) -> Result<()>;
    fn off(&mut self) -> Result<()>;
    /// The state as far as the controller knows it.
    fn state(&self) -> SuctionState;
}

/// The serial device: one ASCII byte per command (`g` on, `s` off), 8N1.
pub struct SerialSuction {
    port: Box<dyn serialport::SerialPort>,
    path: String,
    state: SuctionState,
}

/// Byte that switches the vacuum on.
pub const ON: u8 = b'g';
/// Byte that switches it off.
pub const OFF: u8 = b's';
/// The device's baud rate.
pub const BAUD: u32 = 9600;

impl SerialSuction {
    /// Opens `path` (e.g. `/dev/ttyACM0`) at [`BAUD`] and switches the
    /// vacuum off, so the state starts known. Errors: the port cannot be
    /// opened or written.
    pub fn open(path: &str) -> Result<Self> {
        let port = serialport::new(path, BAUD)
            .timeout(Duration::from_secs(1))
            .open()
            .map_err(|e| RobotError::Suction(format!("opening {path}: {e}")))?;
        let mut s = Self {
            port,
            path: path.to_string(),
            state: SuctionState::Unknown,
        };
        s.off()?;
        Ok(s)
    }

    fn send(&mut self, byte: u8, to: SuctionState) -> Result<()> {
        self.state = SuctionState::Unknown;
        self.port
            .write_all(&[byte])
            .and_then(|()| self.port.flush())
            .map_err(|e| {
                RobotError::Suction(format!("writing {:?} to {}: {e}", byte as char, self.path))
            })?;
        self.state = to;
        Ok(())
    }
}

impl Suction for SerialSuction {
    fn on(&mut self) -> Result<()> {
        self.send(ON, SuctionState::On)
    }
    fn off(&mut self) -> Result<()> {
        self.send(OFF, SuctionState::Off)
    }
    fn state(&self) -> SuctionState {
        self.state
    }
}

/// A suction that only remembers what it was told (dry runs, tests);
/// `commands` lists them in order.
#[derive(Debug)]
pub struct FakeSuction {
    pub commands: Vec<SuctionState>,
    state: SuctionState,
}

impl Default for FakeSuction {
    fn default() -> Self {
        Self {
            commands: Vec::new(),
            state: SuctionState::Off,
        }
    }
}

impl Suction for FakeSuction {
    fn on(&mut self) -> Result<()> {
        self.commands.push(SuctionState::On);
        self.state = SuctionState::On;
        Ok(())
    }
    fn off(&mut self) -> Result<()> {
        self.commands.push(SuctionState::Off);
        self.state = SuctionState::Off;
        Ok(())
    }
    fn state(&self) -> SuctionState {
        self.state
    }
}
