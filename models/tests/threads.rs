//! A `Policy` and its `CompiledPolicy` are `Send + Sync` (asserted at compile time in lib.rs):
//! two compiled steps driven from two threads at once, one step behind a lock driven from both,
//! and a policy moved to another thread all give exactly the single-threaded actions.

use std::sync::Mutex;
use worldtokens_engine::DType;
use worldtokens_models::policy::{CompileOptions, Observation, Policy};
use worldtokens_test_support::engines::{engine, Setup};
use worldtokens_test_support::{fixture, package};

#[test]
fn compiled_steps_on_other_threads_give_the_single_threaded_actions() {
    let e = engine(Setup::Features);
    let dir = package::package("threads");
    let policy = Policy::load(e, &dir, DType::F32).unwrap();
    let views: Vec<_> = ["view0.png", "view1.png"]
        .iter()
        .map(|v| worldtokens_loader::Rgb8::open(&fixture("qwen3vl/tiny-a").join(v)).unwrap())
        .collect();
    let sizes: Vec<(usize, usize)> = views.iter().map(|v| (v.width, v.height)).collect();
    let opts = CompileOptions { with_state: true, ..CompileOptions::new(&sizes) };
    // The two streams differ in every input (views of the same sizes, instruction, state, noise),
    // so actions crossed between threads, or an input of one leaking into the other, show.
    let inverted: Vec<_> = views
        .iter()
        .map(|v| worldtokens_loader::Rgb8::new(v.width, v.height, v.data.iter().map(|p| 255 - p).collect()).unwrap())
        .collect();
    let (state_a, state_b) = ([0.1f32, -0.2, 0.3, 0.0, 0.5], [-0.4f32, 0.6, 0.0, 0.2, -0.1]);
    let noise = |k: f32| -> &'static [f32] { (0..56).map(|i| (i as f32 * k).sin()).collect::<Vec<_>>().leak() };
    let (na, nb) = (noise(0.37), noise(1.91));
    let input_a = (&views, "pick up the cup", &state_a);
    let input_b = (&inverted, "open the drawer", &state_b);
    let obs = |n: &'static [f32]| {
        let (images, instruction, state) = if std::ptr::eq(n, na) { input_a } else { input_b };
        Observation { images, instruction, state: Some(state), noise: Some(n), prefix: None }
    };

    // Single-threaded: the references.
    let mut a = policy.compile(e, &opts).unwrap();
    let mut b = policy.compile(e, &opts).unwrap();
    let want_a = a.act(e, &obs(na)).unwrap().actions;
    let want_b = b.act(e, &obs(nb)).unwrap().actions;
    assert_ne!(want_a, want_b);

    // Two compiled steps, each on its own thread, stepping at the same time.
    std::thread::scope(|s| {
        let ta = s.spawn(|| (0..4).map(|_| a.act(e, &obs(na)).unwrap().actions).collect::<Vec<_>>());
        let tb = s.spawn(|| (0..4).map(|_| b.act(e, &obs(nb)).unwrap().actions).collect::<Vec<_>>());
        for got in ta.join().unwrap() {
            assert_eq!(got, want_a, "thread A");
        }
        for got in tb.join().unwrap() {
            assert_eq!(got, want_b, "thread B");
        }
    });

    // One compiled step behind a lock, driven from both threads in turn.
    let shared = Mutex::new(a);
    std::thread::scope(|s| {
        for (n, want) in [(na, &want_a), (nb, &want_b), (na, &want_a), (nb, &want_b)] {
            let (shared, obs) = (&shared, &obs);
            s.spawn(move || {
                let got = shared.lock().unwrap().act(e, &obs(n)).unwrap().actions;
                assert_eq!(&got, want);
            });
        }
    });

    // The policy itself moved to another thread, compiled and stepped there.
    drop((shared, b));
    let moved = std::thread::scope(|s| {
        s.spawn(|| {
            let policy = policy;
            let mut c = policy.compile(e, &opts).unwrap();
            c.act(e, &obs(na)).unwrap().actions
        })
        .join()
        .unwrap()
    });
    assert_eq!(moved, want_a);
    std::fs::remove_dir_all(&dir).unwrap();
}
