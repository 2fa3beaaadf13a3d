//! Where the per-dispatch cost of a replayed graph goes: the same tiny kernel 2000 times, writing
//! one buffer (a barrier between dispatches) or 2000 buffers (no hazards).
use worldtokens_engine::kernels;
use worldtokens_engine::{probe, DeviceOptions, Engine};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let e = Engine::new(&DeviceOptions::default())?;
    let n = 2000;
    let a = e.upload("a", &[64], &[1.0; 64])?;
    let ys: Vec<_> = (0..n).map(|i| e.zeros(&format!("y{i}"), &[64])).collect::<Result<_, _>>()?;
    let mut rec = e.recorder();
    for y in &ys {
        kernels::axpy(&mut rec, 0.5, &a, y)?;
    }
    let g = rec.finish()?;
    let (gpu, src) = probe::median_ms(&g, 5)?;
    let (wall, _) = probe::median_wall_ms(&g, 5)?;
    println!("distinct outputs: {:.1} µs/dispatch wall, {:.1} µs {src}", wall * 1e3 / n as f64, gpu * 1e3 / n as f64);
    let g = probe::dispatch_graph(&e, n)?;
    let (gpu, src) = probe::median_ms(&g, 5)?;
    let (wall, _) = probe::median_wall_ms(&g, 5)?;
    let encode = g.run()?.encode_ms;
    println!("one output:       {:.1} µs/dispatch wall, {:.1} µs {src}", wall * 1e3 / n as f64, gpu * 1e3 / n as f64);
    println!("encoding alone:   {:.2} µs/dispatch", encode * 1e3 / n as f64);
    Ok(())
}
