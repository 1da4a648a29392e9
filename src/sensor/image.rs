//! The camera's colour image, as the sensor produces it and every later stage reads it.

use serde::{Deserialize, Serialize};

/// An 8-bit RGB image, row-major, `width * height` pixels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<[u8; 3]>,
}
