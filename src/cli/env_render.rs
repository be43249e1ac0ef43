//! `kerb env render`: frames and animations of scripted policies.

use super::RenderArgs;

/// Writes the requested PNG and/or GIF.
pub fn render(args: &RenderArgs) -> anyhow::Result<()> {
    let _ = args;
    todo!()
}
