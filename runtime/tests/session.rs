//! The runtime on a package assembled from the fixtures (tiny-a's Qwen3-VL, adapter-a, head-a with
//! a 5-D state encoder, one dataset of statistics): a request's fields are checked in one place and
//! each problem names its field; a `seed` means the same noise as explicit `seeded_noise` and as
//! the first draw of a step compiled with that seed; each view geometry gets its own compiled
//! step and switching between them mixes nothing up; `unnorm_key` applies per request; capture
//! only when asked; errors leave the steps usable; the device thread answers each of two
//! threads with its own request's actions, and, coalescing, runs what queues together as one
//! batch.

use std::time::Duration;
use worldtokens_loader::{resize_bicubic, Resampler, Rgb8};
use worldtokens_models::policy::seeded_noise;
use worldtokens_runtime::{Batching, Error, Field, Metadata, Noise, Options, Request, Runner, Session, State, Steps};
use worldtokens_test_support::compare::{assert_err_over_rms, F32_BOUND};
use worldtokens_test_support::engines::Setup;
use worldtokens_test_support::{fixture, package};

fn views() -> Vec<Rgb8> {
    let dir = fixture("qwen3vl/tiny-a");
    ["view0.png", "view1.png"].iter().map(|v| Rgb8::open(&dir.join(v)).unwrap()).collect()
}

/// The views at another size (each 3/4 of its width and height): another geometry.
fn smaller(views: &[Rgb8]) -> Vec<Rgb8> {
    views.iter().map(|v| resize_bicubic(v, v.width * 3 / 4, v.height * 3 / 4, Resampler::Pil)).collect()
}

fn options(tag: &str) -> Options {
    Options { seed: 9, max_instruction_tokens: 16, ..Options::new(Setup::Features.options(), package::package(tag)) }
}

const STATE: [f32; 5] = [0.1, -0.2, 0.3, 0.0, 0.5];

fn request(views: Vec<Rgb8>, instruction: &str) -> Request {
    Request { state: State::Given(STATE.to_vec()), ..Request::new(views, instruction) }
}

fn field(e: Error) -> (Field, String) {
    match e {
        Error::Invalid(i) => (i.field, i.problem),
        other => panic!("expected a field's problem, got {other}"),
    }
}

fn metadata() -> Metadata {
    Metadata {
        cameras: vec!["agentview".into(), "wrist".into()],
        image_size: None,
        action_horizon: 8,
        action_dim: 7,
        state_dim: 5,
        datasets: vec!["tiny".into()],
        default_dataset: None,
        architecture: "world_tokens",
        random_weights: false,
        adapter: "none".into(),
        max_instruction_tokens: 16,
        max_instruction_bytes: 4096,
    }
}

#[test]
fn request_check_names_each_field() {
    let m = metadata();
    let img = Rgb8::new(4, 3, vec![0; 36]).unwrap();
    let good = request(vec![img.clone(), img.clone()], "x");
    good.check(&m).unwrap();
    let noise = |shape: &[usize], n: usize| Some(Noise { values: vec![0.5; n], shape: shape.to_vec() });
    let cases: Vec<(Request, Field, &str)> = vec![
        (Request { images: vec![img.clone()], ..good.clone() }, Field::Images, "2 cameras (agentview, wrist)"),
        (Request { state: State::Absent, ..good.clone() }, Field::State, "needs a state of 5 values"),
        (Request { state: State::Given(vec![0.0; 3]), ..good.clone() }, Field::State, "has 3 values"),
        (Request { state: State::Given(vec![f32::NAN; 5]), ..good.clone() }, Field::State, "NaN"),
        (Request { noise: noise(&[7, 8], 56), ..good.clone() }, Field::Noise, "(it looks transposed)"),
        (Request { noise: noise(&[8, 7], 55), ..good.clone() }, Field::Noise, "55 values"),
        (Request { noise: noise(&[56], 56), ..good.clone() }, Field::Noise, "must be [8, 7]"),
        (
            Request { noise: Some(Noise { values: vec![f32::INFINITY; 56], shape: vec![8, 7] }), ..good.clone() },
            Field::Noise,
            "infinity",
        ),
        (Request { unnorm_key: Some("libero".into()), ..good.clone() }, Field::UnnormKey, "(tiny)"),
        (Request { instruction: "a".repeat(4097), ..good.clone() }, Field::Instruction, "4097 bytes"),
    ];
    for (req, want, text) in cases {
        let (got, problem) = field(req.check(&m).unwrap_err());
        assert_eq!(got, want, "{problem}");
        assert!(problem.contains(text), "{problem} (wanted `{text}`)");
    }
    for ok in [
        Request { state: State::Skipped, ..good.clone() },
        Request { noise: noise(&[1, 8, 7], 56), ..good.clone() },
        Request { unnorm_key: Some("tiny".into()), ..good.clone() },
    ] {
        ok.check(&m).unwrap();
    }
    let stateless = Metadata { state_dim: 0, ..m };
    let (f, problem) = field(good.check(&stateless).unwrap_err());
    assert!(f == Field::State && problem.contains("no state encoder"), "{problem}");
    Request { state: State::Absent, ..good }.check(&stateless).unwrap();
}

#[test]
fn steps_keep_seeds_geometries_and_datasets_apart() {
    let session = Session::open(&options("steps")).unwrap();
    let mut steps = Steps::new(&session);
    let (big, small) = (views(), smaller(&views()));
    let (h, a) = (session.metadata.action_horizon, session.metadata.action_dim);
    let seeded = |views: &Vec<Rgb8>, seed| Request { seed: Some(seed), ..request(views.clone(), "stack the cups") };

    // A seed is the noise `seeded_noise` gives: as explicit noise, and as the first draw of a
    // step compiled with that seed (the session's seed, 9, for requests that bring neither).
    let a5 = steps.act(&seeded(&big, 5)).unwrap();
    let explicit = Noise { values: seeded_noise(5, h * a), shape: vec![h, a] };
    let e5 = steps.act(&Request { noise: Some(explicit), ..request(big.clone(), "stack the cups") }).unwrap();
    assert_eq!(a5.chunk.actions, e5.chunk.actions, "seed 5 and its explicit noise differ");
    let own = steps.act(&request(big.clone(), "stack the cups")).unwrap();
    assert_eq!(
        own.chunk.actions,
        steps.act(&seeded(&big, 9)).unwrap().chunk.actions,
        "the stream's first draw is not seed 9"
    );
    let next = steps.act(&request(big.clone(), "stack the cups")).unwrap();
    assert_ne!(own.chunk.actions, next.chunk.actions, "the step's own stream must draw on");
    assert_ne!(
        a5.chunk.actions,
        steps.act(&seeded(&big, 6)).unwrap().chunk.actions,
        "seeds 5 and 6 gave the same actions"
    );

    // Another geometry compiles its own step; going back and forth changes nothing.
    let s5 = steps.act(&seeded(&small, 5)).unwrap();
    assert_ne!(s5.chunk.actions, a5.chunk.actions, "other view sizes gave the same actions");
    for _ in 0..2 {
        assert_eq!(steps.act(&seeded(&big, 5)).unwrap().chunk.actions, a5.chunk.actions);
        assert_eq!(steps.act(&seeded(&small, 5)).unwrap().chunk.actions, s5.chunk.actions);
    }

    // The dataset applies per request: the package's one dataset is its default.
    let tiny = steps.act(&Request { unnorm_key: Some("tiny".into()), ..seeded(&big, 5) }).unwrap();
    assert_eq!(tiny.chunk.actions, a5.chunk.actions);
    assert_eq!(tiny.chunk.normalized, a5.chunk.normalized);
    assert_ne!(a5.chunk.actions, a5.chunk.normalized, "the statistics must change the actions");

    // Capture only when asked, of the same step.
    assert!(a5.chunk.capture.is_none());
    let c = steps.act(&Request { capture: true, ..seeded(&big, 5) }).unwrap();
    assert_eq!(c.chunk.actions, a5.chunk.actions);
    assert_eq!(c.chunk.capture.expect("a capture").noise, seeded_noise(5, h * a));

    // A bad request names its field and leaves the steps usable; an instruction too long for
    // the compiled step is the model's error.
    let (f, _) = field(steps.act(&Request { state: State::Absent, ..seeded(&big, 5) }).unwrap_err());
    assert_eq!(f, Field::State);
    let long = steps.act(&Request { instruction: "pick ".repeat(40), ..seeded(&big, 5) }).unwrap_err();
    assert!(long.is_input() && long.to_string().contains("at most 16"), "{long}");
    // One far too long for any tokenization to fit is refused before it is tokenized.
    let bound = session.metadata.max_instruction_bytes;
    let huge = steps.act(&Request { instruction: "pick ".repeat(bound), ..seeded(&big, 5) }).unwrap_err();
    assert_eq!(field(huge).0, Field::Instruction);
    assert_eq!(steps.act(&seeded(&big, 5)).unwrap().chunk.actions, a5.chunk.actions);
}

#[test]
fn the_device_thread_answers_each_caller_with_its_own_request() {
    let runner = Runner::start(options("runner")).unwrap();
    let (big, small) = (views(), smaller(&views()));
    let cases: Vec<Request> = (0..4)
        .map(|i| Request {
            seed: Some(100 + i),
            unnorm_key: (i % 2 == 0).then(|| "tiny".to_string()),
            ..request(
                if i % 2 == 0 { big.clone() } else { small.clone() },
                ["pick up the cup", "open the drawer"][i as usize % 2],
            )
        })
        .collect();
    let alone: Vec<Vec<f32>> = cases.iter().map(|r| runner.act(r.clone()).unwrap().chunk.actions).collect();
    for (i, x) in alone.iter().enumerate() {
        for y in &alone[i + 1..] {
            assert_ne!(x, y, "two different requests gave the same actions");
        }
    }
    // Two threads, each with its own requests, many times over, interleaved on the device thread.
    std::thread::scope(|s| {
        for t in 0..2 {
            let (runner, cases, alone) = (runner.clone(), &cases, &alone);
            s.spawn(move || {
                for round in 0..3 {
                    for i in (t..cases.len()).step_by(2) {
                        let got = runner.act(cases[i].clone()).unwrap().chunk.actions;
                        assert_eq!(got, alone[i], "thread {t} round {round} request {i} got another's actions");
                    }
                }
            });
        }
    });
}

#[test]
fn a_coalescing_runner_batches_what_queues_together_and_each_gets_its_own_answer() {
    let batching = Batching { max_batch: 4, coalesce: Some(Duration::from_millis(300)) };
    let runner = Runner::start(Options { batching, ..options("coalesce") }).unwrap();
    let (big, small) = (views(), smaller(&views()));
    let cases: Vec<Request> = (0..5)
        .map(|i| Request {
            seed: Some(200 + i),
            ..request(if i == 1 { small.clone() } else { big.clone() }, &format!("stack block {i}"))
        })
        .collect();
    // One at a time (each waits for its answer), nothing queues behind a request: batches of one.
    let alone: Vec<Vec<f32>> = cases
        .iter()
        .map(|r| {
            let reply = runner.act(r.clone()).unwrap();
            assert_eq!(reply.batch, 1);
            reply.chunk.actions
        })
        .collect();
    // All five queued at once: the first four are taken together (three of one geometry run as
    // one step, the smaller views as another), the fifth is past its window when the device is
    // free again and runs alone.
    let waits: Vec<_> = cases.iter().map(|r| runner.submit(r.clone()).unwrap()).collect();
    let replies: Vec<_> = waits.into_iter().map(|w| w.recv().unwrap().unwrap()).collect();
    let batches: Vec<usize> = replies.iter().map(|r| r.batch).collect();
    assert_eq!(batches, [3, 1, 3, 3, 1]);
    for (i, (r, want)) in replies.iter().zip(&alone).enumerate() {
        assert_err_over_rms(&format!("request {i} (batch {})", r.batch), &r.chunk.actions, want, F32_BOUND);
    }
}
