//! Real devices: the OpenCV camera and the MegaPi on a serial port, and the signals
//! that must stop its wheels.

pub mod camera;
pub mod serial;
pub mod signals;
