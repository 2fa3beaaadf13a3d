//! One control step (`wt_policy_act`) and its timings (`wt_policy_timing`).

use crate::boundary::{c_string, guard, optional_text, required, slice, text, wt_error, wt_status, Failure};
use crate::policy::wt_policy;
use std::ffi::c_char;
use worldtokens_loader::{limits, Rgb8};
use worldtokens_runtime::{Metadata, Noise, Prefix, Request, Schedule, State};

/// One camera view: 8-bit RGB pixels, row by row, `row_stride` bytes from one row's start to the
/// next (at least 3 × width; more when rows are padded).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct wt_view {
    pub data: *const u8,
    pub height: u32,
    pub width: u32,
    pub row_stride: usize,
}

/// A step's input. All zeros except the views and the instruction is a step without a state,
/// with the handle's own noise stream, for the package's default dataset.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct wt_step {
    /// One view per camera, in the policy's camera order (`wt_policy_camera`).
    pub views: *const wt_view,
    pub view_count: usize,
    /// The instruction, UTF-8, NUL-terminated.
    pub instruction: *const c_char,
    /// The robot state, `state_len` values (`state_dim` of `wt_info`); NULL when the policy has
    /// no state encoder.
    pub state: *const f32,
    pub state_len: usize,
    /// Run a policy that has a state encoder without its state token (with `state` NULL; only
    /// meaningful if it was trained to work without one).
    pub skip_state: bool,
    /// Explicit initial noise, action_horizon × action_dim values row by row; NULL: the noise of
    /// `seed` when `has_seed`, else the handle's seeded stream.
    pub noise: *const f32,
    pub noise_len: usize,
    /// When true, the initial noise is the one `seed` gives: the same numbers as
    /// `worldtokens act --seed`, a server request's seed and Python's `seed=`.
    pub has_seed: bool,
    pub seed: u64,
    /// The dataset whose statistics un-normalize the actions; NULL: the package's default.
    pub unnorm_key: *const c_char,
    /// Real-time chunking (docs/C_API.md): what the previous chunk planned for this chunk's first
    /// K rows, K × action_dim floats row by row in robot units (1 ≤ K ≤ action_horizon); the
    /// chunk is guided towards it. NULL: a plain step (the fields below are then ignored).
    pub prev_actions: *const f32,
    pub prev_actions_len: usize,
    /// d: the actions that execute before this chunk arrives.
    pub inference_delay: usize,
    /// P: rows from P on are not guided; 0: every row given (K).
    pub prefix_horizon: usize,
    /// "exp", "linear", "ones" or "zeros"; NULL: "exp".
    pub prefix_schedule: *const c_char,
    /// β, the largest guidance weight; 0: 5, the method's default.
    pub max_guidance: f32,
}

/// Run one control step: `actions` receives the chunk, action_horizon × action_dim floats row by
/// row, in robot units; `capacity` is how many floats it holds. On failure `actions` is not
/// written. Steps from several threads on one handle run one after another.
///
/// # Safety
/// `policy` is NULL or an open handle; `step` is NULL or valid, its pointers valid for their
/// lengths (each view's `data` for `row_stride × (height − 1) + 3 × width` bytes), its strings
/// NUL-terminated; `actions` is NULL or holds `capacity` floats; `error` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn wt_policy_act(
    policy: *mut wt_policy,
    step: *const wt_step,
    actions: *mut f32,
    capacity: usize,
    error: *mut *mut wt_error,
) -> wt_status {
    guard(error, || {
        let p = unsafe { required(policy.cast_const(), "policy") }?;
        let s = unsafe { required(step, "step") }?;
        let m = &p.runner.metadata;
        let floats = output_floats(m, actions, capacity, 1)?;
        let request = unsafe { request(s, m.action_horizon, m.action_dim) }?;
        let reply = p.runner.act(request)?;
        let out = unsafe { std::slice::from_raw_parts_mut(actions, floats) };
        out.copy_from_slice(&reply.chunk.actions);
        record_timing(p, &reply);
        Ok(())
    })
}

/// The floats `chunks` chunks take, checked against the caller's buffer before anything runs.
fn output_floats(m: &Metadata, actions: *mut f32, capacity: usize, chunks: usize) -> Result<usize, Failure> {
    if actions.is_null() {
        return Err(Failure::null("actions (the output buffer)"));
    }
    let (h, a) = (m.action_horizon, m.action_dim);
    let needed = (h * a)
        .checked_mul(chunks)
        .ok_or_else(|| Failure::argument(format!("{chunks} chunks of {h} × {a} floats overflow a buffer")))?;
    if capacity < needed {
        let what = match chunks {
            1 => format!("the chunk is {h} × {a} = {needed}"),
            n => format!("{n} chunks of {h} × {a} need {needed}"),
        };
        return Err(Failure::new(
            wt_status::WT_ERROR_BUFFER_TOO_SMALL,
            format!("the actions buffer holds {capacity} floats; {what}"),
        ));
    }
    Ok(needed)
}

/// The reply's timings as the handle's last, by the names Python's `timing` uses.
fn record_timing(p: &wt_policy, reply: &worldtokens_runtime::Reply) {
    let mut timing = vec![(c_string("infer_ms"), reply.infer_ms)];
    timing.extend(reply.chunk.gpu_ms.iter().map(|(name, ms)| (c_string(&format!("{name}_ms")), *ms)));
    *p.last_timing.lock().unwrap_or_else(|e| e.into_inner()) = Some(timing);
}

/// Run `count` steps at once: those of one view geometry (view sizes, a state or not) as one
/// batched step, every weight read once for all of them; each step's chunk is the one it gets
/// alone, to within f32 rounding. Step i's chunk goes to `actions + i × H × A`; `capacity` must
/// hold `count × H × A` floats. `statuses` (NULL, or `count` entries) receives each step's status;
/// a failed step's actions are not written and never fail the others. Returns `WT_OK` when every
/// step succeeded, else the first failed step's status, with its message (naming the step) in
/// `*error`.
///
/// # Safety
/// `policy` is NULL or an open handle; `steps` is NULL or points to `count` steps, each valid as
/// for `wt_policy_act`; `actions` is NULL or holds `capacity` floats; `statuses` is NULL or holds
/// `count` entries; `error` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn wt_policy_act_batch(
    policy: *mut wt_policy,
    steps: *const wt_step,
    count: usize,
    actions: *mut f32,
    capacity: usize,
    statuses: *mut wt_status,
    error: *mut *mut wt_error,
) -> wt_status {
    guard(error, || {
        let p = unsafe { required(policy.cast_const(), "policy") }?;
        let steps = unsafe { slice(steps, count, "steps") }?;
        if steps.is_empty() {
            return Err(Failure::argument("count is 0; give at least one step"));
        }
        let m = &p.runner.metadata;
        let floats = m.action_horizon * m.action_dim;
        let needed = output_floats(m, actions, capacity, steps.len())?;
        // Each step's own problem stays its own: the well-formed steps run together.
        let mut failures: Vec<Option<Failure>> = Vec::with_capacity(steps.len());
        let mut requests = Vec::new();
        for s in steps {
            match unsafe { request(s, m.action_horizon, m.action_dim) } {
                Ok(r) => {
                    requests.push(r);
                    failures.push(None);
                }
                Err(f) => failures.push(Some(f)),
            }
        }
        let mut answers = p.runner.act_batch(requests)?.into_iter();
        let out = unsafe { std::slice::from_raw_parts_mut(actions, needed) };
        for (i, failure) in failures.iter_mut().enumerate() {
            if failure.is_some() {
                continue;
            }
            match answers.next().expect("one answer per request") {
                Ok(reply) => {
                    out[i * floats..(i + 1) * floats].copy_from_slice(&reply.chunk.actions);
                    record_timing(p, &reply);
                }
                Err(e) => *failure = Some(Failure::from(e)),
            }
        }
        if !statuses.is_null() {
            let st = unsafe { std::slice::from_raw_parts_mut(statuses, steps.len()) };
            for (s, f) in st.iter_mut().zip(&failures) {
                *s = f.as_ref().map_or(wt_status::WT_OK, |f| f.status);
            }
        }
        match failures.into_iter().enumerate().find_map(|(i, f)| f.map(|f| (i, f))) {
            None => Ok(()),
            Some((i, f)) => Err(Failure::new(f.status, format!("step {i}: {}", f.message))),
        }
    })
}

/// The request a step describes, its pointers checked and its data copied.
///
/// # Safety
/// As `wt_policy_act`'s `step`.
unsafe fn request(s: &wt_step, horizon: usize, dim: usize) -> Result<Request, Failure> {
    let views = unsafe { slice(s.views, s.view_count, "step.views") }?;
    let images = views.iter().enumerate().map(|(i, v)| unsafe { image(v, i) }).collect::<Result<Vec<_>, _>>()?;
    let instruction = unsafe { text(s.instruction, "step.instruction") }?;
    let state = unsafe { slice(s.state, s.state_len, "step.state") }?;
    let state = match (s.state.is_null(), s.skip_state) {
        (false, true) => return Err(Failure::argument("step.state is given and step.skip_state is set; choose one")),
        (false, false) => State::Given(state.to_vec()),
        (true, true) => State::Skipped,
        (true, false) => State::Absent,
    };
    let noise = match s.noise.is_null() {
        true if s.noise_len > 0 => return Err(Failure::null(&format!("step.noise (with length {})", s.noise_len))),
        true => None,
        false => {
            let values = unsafe { slice(s.noise, s.noise_len, "step.noise") }?.to_vec();
            // A flat buffer of the chunk's size is (H, A); any other length is reported as given.
            let shape = if values.len() == horizon * dim { vec![horizon, dim] } else { vec![values.len()] };
            Some(Noise { values, shape })
        }
    };
    let prefix = match s.prev_actions.is_null() {
        true if s.prev_actions_len > 0 => {
            return Err(Failure::null(&format!("step.prev_actions (with length {})", s.prev_actions_len)))
        }
        true => None,
        false => {
            let values = unsafe { slice(s.prev_actions, s.prev_actions_len, "step.prev_actions") }?.to_vec();
            // Whole rows are (K, A); any other length is reported as given.
            let shape =
                if dim > 0 && values.len() % dim == 0 { vec![values.len() / dim, dim] } else { vec![values.len()] };
            let schedule = match unsafe { optional_text(s.prefix_schedule, "step.prefix_schedule") }? {
                Some(name) => {
                    Schedule::parse(name).map_err(|e| Failure::argument(format!("step.prefix_schedule: {e}")))?
                }
                None => Schedule::Exp,
            };
            Some(Prefix {
                delay: s.inference_delay,
                horizon: (s.prefix_horizon > 0).then_some(s.prefix_horizon),
                schedule,
                max_guidance: if s.max_guidance == 0.0 { 5.0 } else { s.max_guidance },
                ..Prefix::new(values, shape)
            })
        }
    };
    Ok(Request {
        state,
        noise,
        seed: s.has_seed.then_some(s.seed),
        unnorm_key: unsafe { optional_text(s.unnorm_key, "step.unnorm_key") }?.map(str::to_string),
        prefix,
        ..Request::new(images, instruction)
    })
}

/// A view's pixels copied out of the caller's (possibly padded) rows.
///
/// # Safety
/// `v.data` is valid for `row_stride × (height − 1) + 3 × width` bytes.
unsafe fn image(v: &wt_view, i: usize) -> Result<Rgb8, Failure> {
    let (w, h) = (v.width as usize, v.height as usize);
    if w == 0 || h == 0 || w > limits::MAX_IMAGE_SIDE || h > limits::MAX_IMAGE_SIDE {
        return Err(Failure::argument(format!(
            "step.views[{i}] is {w} × {h}; each side must be 1 to {} pixels",
            limits::MAX_IMAGE_SIDE
        )));
    }
    let row = 3 * w;
    if v.row_stride < row {
        return Err(Failure::argument(format!(
            "step.views[{i}] has row_stride {} bytes; a row of {w} RGB pixels needs at least {row}",
            v.row_stride
        )));
    }
    let span = (h - 1).checked_mul(v.row_stride).and_then(|b| b.checked_add(row));
    let span = span.ok_or_else(|| Failure::argument(format!("step.views[{i}]: its rows span more than memory")))?;
    let bytes = unsafe { slice(v.data, span, &format!("step.views[{i}].data")) }?;
    let mut data = Vec::with_capacity(row * h);
    for r in 0..h {
        data.extend_from_slice(&bytes[r * v.row_stride..r * v.row_stride + row]);
    }
    Rgb8::new(w, h, data).map_err(|e| Failure::argument(format!("step.views[{i}]: {e}")))
}

/// A timing of the last step that finished on this handle, in milliseconds, by the names Python's
/// `Policy.timing` uses: "infer_ms" (the whole step, a first compile included) and, where the
/// adapter has timestamps, "vision_ms", "text_ms", "adapter_ms" (world_tokens) and "head_ms".
/// `WT_ERROR_UNAVAILABLE` when no step has finished or the adapter did not measure that name.
///
/// # Safety
/// `policy` is NULL or an open handle; `name` NULL or NUL-terminated; `ms` NULL or writable;
/// `error` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn wt_policy_timing(
    policy: *const wt_policy,
    name: *const c_char,
    ms: *mut f64,
    error: *mut *mut wt_error,
) -> wt_status {
    guard(error, || {
        let p = unsafe { required(policy, "policy") }?;
        let name = unsafe { text(name, "name") }?;
        if ms.is_null() {
            return Err(Failure::null("ms"));
        }
        let last = p.last_timing.lock().unwrap_or_else(|e| e.into_inner());
        let Some(timing) = last.as_ref() else {
            return Err(Failure::new(wt_status::WT_ERROR_UNAVAILABLE, "no step has finished on this policy yet"));
        };
        let Some((_, value)) = timing.iter().find(|(n, _)| n.to_bytes() == name.as_bytes()) else {
            let known: Vec<_> = timing.iter().map(|(n, _)| n.to_string_lossy().into_owned()).collect();
            return Err(Failure::new(
                wt_status::WT_ERROR_UNAVAILABLE,
                format!("no timing `{name}` for the last step (it has {})", known.join(", ")),
            ));
        };
        unsafe { *ms = *value };
        Ok(())
    })
}
