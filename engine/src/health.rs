//! The device's health as the engine sees it: a loss, and errors no error scope captured (wgpu's
//! default for those is a panic; the engine turns them into errors instead).

use crate::error::{Error, Result};
use std::sync::{Arc, Mutex};

/// What the device reported outside any error scope: that it was lost, and errors no scope
/// captured (wgpu's default for those is a panic; the engine turns them into errors instead).
#[derive(Debug, Default)]
pub(crate) struct Health {
    lost: Mutex<Option<String>>,
    uncaptured: Mutex<Vec<String>>,
}

impl Health {
    /// Route the device's loss and its uncaptured errors here instead of panicking.
    pub(crate) fn watch(self: &Arc<Self>, device: &wgpu::Device) {
        let h = self.clone();
        device.set_device_lost_callback(move |reason, message| {
            let m = if message.is_empty() { format!("{reason:?}") } else { format!("{reason:?}: {message}") };
            *h.lost.lock().unwrap_or_else(|p| p.into_inner()) = Some(m);
        });
        let h = self.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            let mut errors = h.uncaptured.lock().unwrap_or_else(|p| p.into_inner());
            if errors.len() < 16 {
                errors.push(e.to_string());
            }
        }));
    }

    /// An error if the device is lost or has reported an error nobody captured (taken, so it is
    /// reported once). With `poll`, a non-blocking poll first gives wgpu the chance to notice a
    /// loss (its callback runs from polls).
    pub(crate) fn check(&self, device: &wgpu::Device, poll: bool) -> Result<()> {
        if poll && self.lost.lock().map_or(true, |l| l.is_none()) {
            let _ = device.poll(wgpu::PollType::Poll);
        }
        if let Some(m) = self.lost.lock().unwrap_or_else(|p| p.into_inner()).clone() {
            return Err(Error::DeviceLost(m));
        }
        let mut errors = self.uncaptured.lock().unwrap_or_else(|p| p.into_inner());
        if !errors.is_empty() {
            let all = std::mem::take(&mut *errors);
            return Err(Error::Gpu(format!("an earlier GPU operation failed: {}", all.join("; "))));
        }
        Ok(())
    }
}
