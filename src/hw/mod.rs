//! Real devices: the OpenCV camera and the MegaPi on a serial port.

pub mod camera;
pub mod serial;
