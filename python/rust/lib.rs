//! The `worldtokens` Python module: `Policy` runs a policy package on its own device thread
//! (`worldtokens_runtime::Runner`), so a step releases the GIL while it waits, and other Python threads keep
//! running. Inputs are NumPy arrays in NumPy's order: images (H, W, 3) uint8, state (S,), noise
//! (H, A); actions come back as an (H, A) float32 array.

use numpy::{
    AllowTypeChange, PyArray2, PyArrayLike1, PyArrayLike2, PyArrayMethods, PyReadonlyArray3, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use std::path::PathBuf;
use std::sync::Mutex;
use worldtokens_engine::DeviceOptions;
use worldtokens_loader::Rgb8;
use worldtokens_runtime::{cache, Error, Noise, Options, Prefix, Reply, Request, Runner, Schedule, State};

/// The caller's mistakes are `ValueError`s; the engine's, the device's and the package's
/// `RuntimeError`s.
fn runtime(e: Error) -> PyErr {
    match e.is_input() {
        true => PyValueError::new_err(e.to_string()),
        false => PyRuntimeError::new_err(e.to_string()),
    }
}

/// A World Tokens policy: `Policy(path=None, adapter=None, dtype=None, software=False, seed=0)`.
/// No path means the built-in `small` random-weight policy (synthesized once into the cache).
#[pyclass(module = "worldtokens", subclass)]
struct Policy {
    runner: Runner,
    /// The last step's reply, for `timing`. Behind a lock so `act` takes `&self`: several Python
    /// threads may step one policy at once (their steps queue on the device thread); a `&mut self`
    /// method would fail the second with "Already borrowed" while the first waits without the GIL.
    last: Mutex<Option<Reply>>,
}

/// (H, W, 3) uint8 arrays as images; non-contiguous arrays are copied in order.
fn images(list: Vec<PyReadonlyArray3<u8>>) -> PyResult<Vec<Rgb8>> {
    list.iter()
        .enumerate()
        .map(|(i, a)| {
            let shape = a.shape();
            if shape[2] != 3 {
                return Err(PyValueError::new_err(format!(
                    "image {i} has shape {shape:?}; images are (H, W, 3) uint8, NumPy's HWC order"
                )));
            }
            let data = match a.as_slice() {
                Ok(s) => s.to_vec(),
                Err(_) => a.as_array().iter().copied().collect(),
            };
            Rgb8::new(shape[1], shape[0], data).map_err(|e| PyValueError::new_err(format!("image {i}: {e}")))
        })
        .collect()
}

/// A request from `act`'s arguments (NumPy's arrays as given).
fn request(
    images: Vec<PyReadonlyArray3<u8>>,
    instruction: String,
    state: Option<PyArrayLike1<f32, AllowTypeChange>>,
    noise: Option<PyArrayLike2<f32, AllowTypeChange>>,
    seed: Option<u64>,
    unnorm_key: Option<String>,
) -> PyResult<Request> {
    Ok(Request {
        state: state.map_or(State::Absent, |s| State::Given(s.as_array().to_vec())),
        noise: noise.map(|n| Noise { values: n.as_array().iter().copied().collect(), shape: n.shape().to_vec() }),
        seed,
        unnorm_key,
        ..Request::new(self::images(images)?, instruction)
    })
}

#[pymethods]
impl Policy {
    #[new]
    #[pyo3(signature = (path=None, adapter=None, dtype=None, software=false, seed=0))]
    fn new(
        py: Python<'_>,
        path: Option<PathBuf>,
        adapter: Option<String>,
        dtype: Option<String>,
        software: bool,
        seed: u64,
    ) -> PyResult<Policy> {
        let runner = py.detach(|| {
            let model = match path {
                Some(p) => p,
                None => cache::preset_package("small", &mut |_, _| {})?,
            };
            // Kernel choices cached where the CLI caches them (`worldtokens tune` fills it).
            let device = DeviceOptions {
                adapter_name: adapter,
                software,
                tuning_cache: Some(cache::folder()),
                ..Default::default()
            };
            Runner::start(Options { dtype, seed, ..Options::new(device, model) })
        });
        Ok(Policy { runner: runner.map_err(runtime)?, last: Mutex::new(None) })
    }

    /// One control step: `images` one per camera in the package's order, the instruction, the
    /// state when the policy has one, and either explicit `noise` (H, A) or a `seed` for it
    /// (otherwise the policy's own seeded stream). Returns the (H, A) actions in robot units.
    ///
    /// Real-time chunking: `prev_actions` (K, A), what the previous chunk planned for this
    /// chunk's first K rows in robot units, guides the chunk towards it; `inference_delay` (d,
    /// the actions that execute before this chunk arrives), `prefix_horizon` (P, rows from P on
    /// unguided; default K), `prefix_schedule` (exp, linear, ones, zeros) and `max_guidance` (β)
    /// shape the guidance (docs/REFERENCE.md §9.5).
    #[pyo3(signature = (images, instruction, state=None, noise=None, seed=None, unnorm_key=None,
        prev_actions=None, inference_delay=0, prefix_horizon=None, prefix_schedule="exp", max_guidance=5.0))]
    #[allow(clippy::too_many_arguments)]
    fn act<'py>(
        &self,
        py: Python<'py>,
        images: Vec<PyReadonlyArray3<'py, u8>>,
        instruction: String,
        state: Option<PyArrayLike1<'py, f32, AllowTypeChange>>,
        noise: Option<PyArrayLike2<'py, f32, AllowTypeChange>>,
        seed: Option<u64>,
        unnorm_key: Option<String>,
        prev_actions: Option<PyArrayLike2<'py, f32, AllowTypeChange>>,
        inference_delay: usize,
        prefix_horizon: Option<usize>,
        prefix_schedule: &str,
        max_guidance: f32,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let mut request = request(images, instruction, state, noise, seed, unnorm_key)?;
        if let Some(p) = prev_actions {
            let schedule = Schedule::parse(prefix_schedule).map_err(|e| PyValueError::new_err(e.to_string()))?;
            request.prefix = Some(Prefix {
                delay: inference_delay,
                horizon: prefix_horizon,
                schedule,
                max_guidance,
                ..Prefix::new(p.as_array().iter().copied().collect(), p.shape().to_vec())
            });
        }
        let runner = &self.runner;
        let reply = py.detach(|| runner.act(request)).map_err(runtime)?;
        let out = PyArray2::from_vec2(
            py,
            &reply.chunk.actions.chunks(reply.chunk.action_dim).map(<[f32]>::to_vec).collect::<Vec<_>>(),
        )
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        *self.last.lock().unwrap_or_else(|p| p.into_inner()) = Some(reply);
        Ok(out)
    }

    /// Several observations at once: a list of dicts with the keys of `act`'s arguments
    /// (`images`, `instruction`, and optionally `state`, `noise`, `seed`, `unnorm_key`). Those of
    /// one view geometry run as one batched step, every weight read once for all; each gets the
    /// actions it would get alone. Returns (B, H, A) float32; one GIL release for the whole batch.
    /// The first observation that fails raises, naming its index.
    fn act_batch<'py>(
        &self,
        py: Python<'py>,
        observations: Vec<Bound<'py, PyDict>>,
    ) -> PyResult<Bound<'py, numpy::PyArray3<f32>>> {
        let mut requests = Vec::with_capacity(observations.len());
        for (i, o) in observations.iter().enumerate() {
            let at = |e: PyErr| PyValueError::new_err(format!("observation {i}: {e}"));
            let get = |key: &str| o.get_item(key).map_err(at);
            let images: Vec<PyReadonlyArray3<u8>> = match get("images")? {
                Some(v) => v.extract().map_err(at)?,
                None => return Err(PyValueError::new_err(format!("observation {i} has no `images`"))),
            };
            let instruction: String = match get("instruction")? {
                Some(v) => v.extract().map_err(at)?,
                None => return Err(PyValueError::new_err(format!("observation {i} has no `instruction`"))),
            };
            let state: Option<PyArrayLike1<f32, AllowTypeChange>> =
                get("state")?.filter(|v| !v.is_none()).map(|v| v.extract()).transpose().map_err(at)?;
            let noise: Option<PyArrayLike2<f32, AllowTypeChange>> =
                get("noise")?.filter(|v| !v.is_none()).map(|v| v.extract()).transpose().map_err(at)?;
            let seed: Option<u64> =
                get("seed")?.filter(|v| !v.is_none()).map(|v| v.extract()).transpose().map_err(at)?;
            let unnorm_key: Option<String> =
                get("unnorm_key")?.filter(|v| !v.is_none()).map(|v| v.extract()).transpose().map_err(at)?;
            if get("prev_actions")?.is_some_and(|v| !v.is_none()) {
                return Err(PyValueError::new_err(format!(
                    "observation {i} has `prev_actions`: real-time chunking runs one observation per step; use act()"
                )));
            }
            requests.push(request(images, instruction, state, noise, seed, unnorm_key).map_err(at)?);
        }
        if requests.is_empty() {
            return Err(PyValueError::new_err("act_batch needs at least one observation"));
        }
        let runner = &self.runner;
        let answers = py.detach(|| runner.act_batch(requests)).map_err(runtime)?;
        let mut chunks = Vec::with_capacity(answers.len());
        let mut last = None;
        for (i, a) in answers.into_iter().enumerate() {
            let reply = a.map_err(|e| {
                let err = runtime(e);
                let kind = err.get_type(py);
                PyErr::from_type(kind, format!("observation {i}: {}", err.value(py)))
            })?;
            chunks.push(reply.chunk.actions.chunks(reply.chunk.action_dim).map(<[f32]>::to_vec).collect::<Vec<_>>());
            last = Some(reply);
        }
        let out = numpy::PyArray3::from_vec3(py, &chunks).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        *self.last.lock().unwrap_or_else(|p| p.into_inner()) = last;
        Ok(out)
    }

    /// The timing of the last step: `infer_ms` and the GPU regions (`vision_ms`, …).
    #[getter]
    fn timing<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let last = self.last.lock().unwrap_or_else(|p| p.into_inner());
        let Some(r) = last.as_ref() else { return Ok(None) };
        let d = PyDict::new(py);
        d.set_item("infer_ms", r.infer_ms)?;
        for (name, ms) in &r.chunk.gpu_ms {
            d.set_item(format!("{name}_ms"), ms)?;
        }
        Ok(Some(d))
    }

    /// What the policy is: cameras, chunk shape, state size, datasets, architecture, random weights.
    #[getter]
    fn metadata<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let m = &self.runner.metadata;
        let d = PyDict::new(py);
        d.set_item("cameras", PyList::new(py, &m.cameras)?)?;
        d.set_item("image_size", m.image_size.map(|[w, h]| (h, w)))?;
        d.set_item("action_horizon", m.action_horizon)?;
        d.set_item("action_dim", m.action_dim)?;
        d.set_item("state_dim", m.state_dim)?;
        d.set_item("datasets", PyList::new(py, &m.datasets)?)?;
        d.set_item("architecture", m.architecture)?;
        d.set_item("random_weights", m.random_weights)?;
        d.set_item("adapter", &m.adapter)?;
        Ok(d)
    }
}

/// An image file (PNG or JPEG) as an (H, W, 3) uint8 array, decoded as the engine decodes camera
/// files (JPEG bit-exact to Pillow).
#[pyfunction]
fn load_image<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, numpy::PyArray3<u8>>> {
    let img = Rgb8::open(&path).map_err(|e| PyValueError::new_err(e.to_string()))?;
    let flat = numpy::PyArray1::from_vec(py, img.data);
    flat.reshape([img.height, img.width, 3]).map_err(|e| PyRuntimeError::new_err(e.to_string()))
}

#[pymodule]
fn _worldtokens(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Policy>()?;
    m.add_function(wrap_pyfunction!(load_image, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
