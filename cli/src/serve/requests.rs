//! The two request forms, read from a parsed message straight into [`Request`]s: openpi's plain
//! observation map, and starVLA's `{"type": "infer" | "ping", "request_id", "payload"}` envelope.
//! Every field has one accepted type (and the alternatives real clients send); anything else is an
//! error that names the field and the type received — a field that is present is never ignored.

use super::msgpack::{Out, Value};
use super::numpy;
use worldtokens_loader::Rgb8;
use worldtokens_runtime::{Noise, Prefix, Request, Schedule, State};

/// Which observation keys feed which input, and the sizes the policy takes.
pub struct Keys {
    /// One per camera, in the package's camera order.
    pub images: Vec<String>,
    pub state: String,
    pub prompt: String,
    /// Values of a state and of a noise the policy takes: larger arrays are refused before they
    /// are converted (an f16 array would double in size), with the exact checks after.
    pub state_values: usize,
    pub noise_values: usize,
}

/// The longest client-named identifier (a dataset, a request id, a request type) accepted: it may
/// be repeated back in an error or a log line.
const MAX_NAME: usize = 256;

/// What a message asks for.
pub enum Message<'a> {
    /// An openpi observation.
    Observation(Value<'a>),
    /// starVLA's envelope; `id` is echoed in the reply.
    Envelope { id: Out, kind: EnvelopeKind<'a> },
}

pub enum EnvelopeKind<'a> {
    Ping,
    Infer(Value<'a>),
    /// An envelope that cannot be served (an unknown `type`, a `request_id` of the wrong type):
    /// answered with the error inside the envelope.
    Bad(String),
}

/// Tell the forms apart: a top-level `type` is the envelope's.
pub fn message<'a>(msg: Value<'a>) -> Result<Message<'a>, String> {
    if !matches!(msg, Value::Map(_)) {
        return Err(format!("a request is a msgpack map, got {}", msg.kind()));
    }
    let Some(kind) = msg.get("type")? else { return Ok(Message::Observation(msg)) };
    let id = match msg.get("request_id")? {
        None | Some(Value::Nil) => Out::Nil,
        Some(Value::Uint(u)) => Out::Uint(u),
        Some(Value::Int(i)) => Out::Int(i),
        Some(v @ Value::Str(_)) => match text(v, "request_id").and_then(|id| name(id, "request_id")) {
            Ok(id) => Out::from(id),
            Err(e) => return Ok(Message::Envelope { id: Out::Nil, kind: EnvelopeKind::Bad(e) }),
        },
        Some(v) => {
            let e = format!("`request_id` must be a string, an integer or nil, got {}", v.kind());
            return Ok(Message::Envelope { id: Out::Nil, kind: EnvelopeKind::Bad(e) });
        }
    };
    let kind = match text(kind, "type").and_then(|k| name(k, "type")) {
        Ok("ping") => EnvelopeKind::Ping,
        Ok("infer") => EnvelopeKind::Infer(msg),
        Ok(other) => EnvelopeKind::Bad(format!("unknown request type `{other}` (infer, ping)")),
        Err(e) => EnvelopeKind::Bad(e),
    };
    Ok(Message::Envelope { id, kind })
}

/// An openpi observation as a request.
pub fn observation(obs: &Value, keys: &Keys) -> Result<Request, String> {
    let images = keys
        .images
        .iter()
        .map(|k| match obs.get(k)? {
            Some(v) => image(&v, k),
            None => Err(format!("the observation has no `{k}` (cameras: {})", keys.images.join(", "))),
        })
        .collect::<Result<Vec<_>, _>>()?;
    let instruction = match obs.get(&keys.prompt)? {
        Some(v) => text(v, &keys.prompt)?.to_string(),
        None => return Err(format!("the observation has no `{}`", keys.prompt)),
    };
    let state = obs.get(&keys.state)?.map(|v| vector(&v, &keys.state, keys.state_values)).transpose()?;
    let noise = obs.get("noise")?.map(|v| noise(&v, keys.noise_values)).transpose()?;
    let unnorm_key = dataset(obs.get("unnorm_key")?, "unnorm_key")?;
    let prefix = prefix(obs, keys.noise_values)?;
    Ok(Request {
        state: state.map_or(State::Absent, State::Given),
        noise,
        unnorm_key,
        prefix,
        ..Request::new(images, instruction)
    })
}

/// Real-time chunking's keys (docs/CLI.md): `prev_actions` (K, A) floats, and with it optionally
/// `inference_delay`, `prefix_horizon` (integers), `prefix_schedule` (a string) and
/// `max_guidance` (a number). The others without `prev_actions` are an error, not ignored.
fn prefix(obs: &Value, most: usize) -> Result<Option<Prefix>, String> {
    let Some(v) = obs.get("prev_actions")? else {
        for key in ["inference_delay", "prefix_horizon", "prefix_schedule", "max_guidance"] {
            if obs.get(key)?.is_some() {
                return Err(format!(
                    "`{key}` is given without `prev_actions`, the previous chunk's actions it applies to"
                ));
            }
        }
        return Ok(None);
    };
    let a = numpy::as_array(&v)
        .map_err(|e| format!("`prev_actions`: {e}"))?
        .ok_or_else(|| format!("`prev_actions` must be a float NumPy array (K, A), got {}", v.kind()))?;
    let n: usize = a.shape.iter().product();
    if n > most {
        return Err(format!("`prev_actions` has {n} values; a chunk has {most} (H × A)"));
    }
    let actions = numpy::floats(&a).map_err(|e| format!("`prev_actions`: {e}"))?;
    let mut p = Prefix::new(actions, a.shape);
    let count = |key: &str| -> Result<Option<usize>, String> {
        match obs.get(key)? {
            None | Some(Value::Nil) => Ok(None),
            Some(Value::Uint(u)) => Ok(Some(usize::try_from(u).unwrap_or(usize::MAX))),
            Some(Value::Int(i)) => Err(format!("`{key}` is {i}; it must be 0 or more")),
            Some(other) => Err(format!("`{key}` must be an integer, got {}", other.kind())),
        }
    };
    if let Some(d) = count("inference_delay")? {
        p.delay = d;
    }
    p.horizon = count("prefix_horizon")?;
    if let Some(v) = obs.get("prefix_schedule")? {
        p.schedule = Schedule::parse(text(v, "prefix_schedule")?).map_err(|e| format!("`prefix_schedule`: {e}"))?;
    }
    if let Some(v) = obs.get("max_guidance")? {
        p.max_guidance = v.as_f64().ok_or_else(|| format!("`max_guidance` must be a number, got {}", v.kind()))? as f32;
    }
    Ok(Some(p))
}

/// The examples of a starVLA `infer` envelope, one request each.
pub fn examples(msg: &Value, keys: &Keys) -> Result<Vec<Request>, String> {
    let payload = msg.get("payload")?.ok_or("an infer request needs a `payload`")?;
    if !matches!(payload, Value::Map(_)) {
        return Err(format!("`payload` must be a map, got {}", payload.kind()));
    }
    let examples = match payload.get("examples")? {
        Some(Value::Array(e)) if e.len > 0 => e,
        Some(Value::Array(_)) => return Err("`payload.examples` is empty".into()),
        Some(v) => return Err(format!("`payload.examples` must be a list, got {}", v.kind())),
        None => return Err("the payload has no `examples`".into()),
    };
    let unnorm_key = dataset(payload.get("unnorm_key")?, "payload.unnorm_key")?;
    examples
        .enumerate()
        .map(|(i, ex)| {
            if !matches!(ex, Value::Map(_)) {
                return Err(format!("`examples[{i}]` must be a map, got {}", ex.kind()));
            }
            let images = match ex.get("image")? {
                Some(Value::Array(v)) => v
                    .enumerate()
                    .map(|(j, im)| image(&im, &format!("examples[{i}].image[{j}]")))
                    .collect::<Result<_, _>>()?,
                Some(v) => {
                    return Err(format!("`examples[{i}].image` must be a list of HWC uint8 arrays, got {}", v.kind()))
                }
                None => return Err(format!("`examples[{i}]` has no `image`")),
            };
            let lang = match ex.get("lang")? {
                Some(v) => text(v, &format!("examples[{i}].lang"))?.to_string(),
                None => return Err(format!("`examples[{i}]` has no `lang`")),
            };
            let state =
                ex.get("state")?.map(|v| vector(&v, &format!("examples[{i}].state"), keys.state_values)).transpose()?;
            // Not starVLA's: explicit noise per example, as openpi observations may carry it.
            let noise = ex
                .get("noise")?
                .map(|v| noise(&v, keys.noise_values))
                .transpose()
                .map_err(|e| format!("examples[{i}]: {e}"))?;
            Ok(Request {
                state: state.map_or(State::Absent, State::Given),
                noise,
                unnorm_key: unnorm_key.clone(),
                ..Request::new(images, lang)
            })
        })
        .collect()
}

/// A msgpack str (not bytes: openpi's client sends Python `str` as str).
fn text<'a>(v: Value<'a>, what: &str) -> Result<&'a str, String> {
    v.as_str()
        .map_err(|e| format!("`{what}`: {e}"))?
        .ok_or_else(|| format!("`{what}` must be a string, got {}", v.kind()))
}

/// An identifier of at most `MAX_NAME` bytes.
fn name<'a>(s: &'a str, what: &str) -> Result<&'a str, String> {
    if s.len() > MAX_NAME {
        return Err(format!("`{what}` is {} bytes; at most {MAX_NAME}", s.len()));
    }
    Ok(s)
}

/// The dataset a request names: a string, or nil (or no key) for the package's default. Any other
/// type is an error: falling back to the default statistics would give plausible actions in the
/// wrong units.
fn dataset(v: Option<Value>, what: &str) -> Result<Option<String>, String> {
    match v {
        None | Some(Value::Nil) => Ok(None),
        Some(v @ Value::Str(_)) => Ok(Some(name(text(v, what)?, what)?.to_string())),
        Some(other) => Err(format!("`{what}` must be a string (a dataset name) or nil, got {}", other.kind())),
    }
}

/// An (H, W, 3) uint8 array as an image (numpy's order: rows first).
fn image(v: &Value, what: &str) -> Result<Rgb8, String> {
    let a = numpy::as_array(v)
        .map_err(|e| format!("`{what}`: {e}"))?
        .ok_or_else(|| format!("`{what}` must be a NumPy array (H, W, 3) of uint8, got {}", v.kind()))?;
    if a.dtype != "|u1" || a.shape.len() != 3 || a.shape[2] != 3 {
        return Err(format!("`{what}` is {} {:?}; images are (H, W, 3) uint8 (numpy's HWC)", a.dtype, a.shape));
    }
    Rgb8::new(a.shape[1], a.shape[0], a.data.to_vec()).map_err(|e| format!("`{what}`: {e}"))
}

/// A state: a 1-D float array, or a list of numbers (what a client that converted to a Python
/// list sends).
fn vector(v: &Value, what: &str, most: usize) -> Result<Vec<f32>, String> {
    let too_many = |n: usize| format!("`{what}` has {n} values; the policy takes at most {most}");
    if let Some(a) = numpy::as_array(v).map_err(|e| format!("`{what}`: {e}"))? {
        if a.shape.len() != 1 {
            return Err(format!("`{what}` must be one vector, got shape {:?}", a.shape));
        }
        if a.shape[0] > most {
            return Err(too_many(a.shape[0]));
        }
        return numpy::floats(&a).map_err(|e| format!("`{what}`: {e}"));
    }
    match v {
        Value::Array(items) if items.len > most => Err(too_many(items.len)),
        Value::Array(items) => items
            .map(|x| x.as_f64().map(|f| f as f32).ok_or(x.kind()))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|kind| format!("`{what}` must be a list of numbers, got one holding {kind}")),
        v => Err(format!("`{what}` must be a float array or a list of numbers, got {}", v.kind())),
    }
}

/// The noise as sent, a float array; its shape is checked with the rest of the request.
fn noise(v: &Value, most: usize) -> Result<Noise, String> {
    let a = numpy::as_array(v)
        .map_err(|e| format!("`noise`: {e}"))?
        .ok_or_else(|| format!("`noise` must be a float NumPy array, got {}", v.kind()))?;
    let n: usize = a.shape.iter().product();
    if n > most {
        return Err(format!("`noise` has {n} values; the policy's chunk has {most} (H × A)"));
    }
    let values = numpy::floats(&a).map_err(|e| format!("`noise`: {e}"))?;
    Ok(Noise { values, shape: a.shape })
}
