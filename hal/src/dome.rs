//! The dome role: a set of LEDs at known directions, lit one at a time.

use serde::{Deserialize, Serialize};

use crate::error::ErrorType;

/// Who a dome says it is.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DomeIdentity {
    pub model: String,
    pub firmware: String,
    pub led_count: usize,
}

/// What a dome reports when asked how it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct DomeStatus {
    /// It answered.
    pub responsive: bool,
    /// The LED the host last lit, with its level; `None` when all are off.
    pub lit: Option<(usize, u8)>,
}

/// A light dome. Opening a backend reads its identity and LED directions.
pub trait Dome: ErrorType {
    fn identity(&self) -> Result<DomeIdentity, Self::Error>;

    /// Unit vectors from the object toward each LED, in the image frame
    /// (+x right, +y up, +z toward the camera), in LED order.
    fn directions(&self) -> Result<Vec<[f64; 3]>, Self::Error>;

    /// Lights LED `led` (0-based) alone at `level` (0..=255); every other LED goes off.
    fn light(&mut self, led: usize, level: u8) -> Result<(), Self::Error>;

    /// Switches every LED off.
    fn all_off(&mut self) -> Result<(), Self::Error>;

    /// Asks the dome whether it is alive.
    fn status(&mut self) -> Result<DomeStatus, Self::Error>;

    /// Each LED's position in mm (image frame, origin at the centre of the
    /// field on the object plane), in LED order, when the dome knows its
    /// geometry: `process` then models the LEDs as near point sources.
    fn positions_mm(&self) -> Result<Option<Vec<[f64; 3]>>, Self::Error> {
        Ok(None)
    }
}

impl<T: Dome + ?Sized> Dome for Box<T> {
    fn identity(&self) -> Result<DomeIdentity, Self::Error> {
        (**self).identity()
    }
    fn directions(&self) -> Result<Vec<[f64; 3]>, Self::Error> {
        (**self).directions()
    }
    fn light(&mut self, led: usize, level: u8) -> Result<(), Self::Error> {
        (**self).light(led, level)
    }
    fn all_off(&mut self) -> Result<(), Self::Error> {
        (**self).all_off()
    }
    fn status(&mut self) -> Result<DomeStatus, Self::Error> {
        (**self).status()
    }
    fn positions_mm(&self) -> Result<Option<Vec<[f64; 3]>>, Self::Error> {
        (**self).positions_mm()
    }
}
