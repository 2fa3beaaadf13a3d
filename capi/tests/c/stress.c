/* The C ABI under stress and on every error path, built with AddressSanitizer and
 * UndefinedBehaviorSanitizer by tests/c_abi.rs:
 *
 *   stress PACKAGE VIEW0.png VIEW1.png OPENS
 *
 * 1. open and close the policy OPENS times;
 * 2. two threads step two handles, and two more threads step one shared handle, each with the
 *    same seeds: every chunk must equal the single-threaded one of its seed;
 * 3. a batch (wt_policy_act_batch): each row within the f32 bound of its seed's chunk alone, and
 *    a bad row failing alone;
 * 4. every error path: its status, a message, and an output buffer left untouched.
 * Exits 0 when all hold; prints what failed otherwise. */
#include <worldtokens.h>

#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int failures = 0;

#define CHECK(cond, ...)                                                                                               \
  do {                                                                                                                 \
    if (!(cond)) {                                                                                                     \
      fprintf(stderr, "FAILED %s:%d: ", __FILE__, __LINE__);                                                           \
      fprintf(stderr, __VA_ARGS__);                                                                                    \
      fprintf(stderr, "\n");                                                                                           \
      failures++;                                                                                                      \
    }                                                                                                                  \
  } while (0)

static const char *package;
static wt_view views[2];
static float state[7] = {0.1f, -0.2f, 0.3f, -0.4f, 0.5f, -0.6f, 0.7f};
#define STEPS 3
#define FLOATS 56 /* tiny: 8 x 7 */
static float want[STEPS][FLOATS];

static wt_step step_for(uint64_t seed) {
  wt_step s = {0};
  s.views = views;
  s.view_count = 2;
  s.instruction = "put the black bowl on the plate";
  s.state = state;
  s.state_len = 7;
  s.has_seed = true;
  s.seed = seed;
  return s;
}

static wt_policy *open_policy(void) {
  wt_policy *p = NULL;
  wt_error *e = NULL;
  wt_status s = wt_policy_open(package, NULL, &p, &e);
  CHECK(s == WT_OK, "open %s: %s", package, wt_error_message(e));
  wt_error_free(e);
  return p;
}

/* Step `policy` once per seed and compare with the single-threaded chunks. */
static void *stepper(void *policy) {
  for (uint64_t k = 0; k < STEPS; k++) {
    float got[FLOATS];
    wt_step s = step_for(k);
    wt_error *e = NULL;
    wt_status st = wt_policy_act(policy, &s, got, FLOATS, &e);
    CHECK(st == WT_OK, "threaded step %d: %s", (int)k, wt_error_message(e));
    wt_error_free(e);
    CHECK(st != WT_OK || memcmp(got, want[k], sizeof got) == 0, "threaded step with seed %d differs", (int)k);
  }
  return NULL;
}

/* A call that must fail with `status`, name a problem, and leave `actions` as it was (NaN). */
static void expect_failure(const char *what, wt_status got, wt_status status, wt_error *e, const float *actions) {
  CHECK(got == status, "%s: status %d, expected %d (%s)", what, (int)got, (int)status, wt_error_message(e));
  CHECK(e != NULL && wt_error_status(e) == status, "%s: the error object carries the status", what);
  CHECK(e != NULL && strlen(wt_error_message(e)) > 10, "%s: a message", what);
  if (actions != NULL) {
    for (int i = 0; i < FLOATS; i++) CHECK(isnan(actions[i]), "%s: the actions buffer was written", what);
  }
  printf("%-44s -> %d: %s\n", what, (int)got, wt_error_message(e));
  wt_error_free(e);
}

static void poison(float *actions) {
  for (int i = 0; i < FLOATS; i++) actions[i] = NAN;
}

static void error_paths(wt_policy *p) {
  float actions[FLOATS];
  wt_error *e = NULL;
  wt_step s;
  wt_status st;

/* The call's status is taken before the error is read (C leaves argument order unspecified). */
#define EXPECT(what, status, call, actions_ptr)                                                                        \
  do {                                                                                                                 \
    e = NULL;                                                                                                          \
    st = call;                                                                                                         \
    expect_failure(what, st, status, e, actions_ptr);                                                                  \
  } while (0)
#define ACT(what, status, step_ptr, cap)                                                                               \
  do {                                                                                                                 \
    poison(actions);                                                                                                   \
    e = NULL;                                                                                                          \
    st = wt_policy_act(p, step_ptr, actions, cap, &e);                                                                 \
    expect_failure(what, st, status, e, actions);                                                                      \
  } while (0)

  s = step_for(0);
  poison(actions);
  EXPECT("act: NULL policy", WT_ERROR_NULL, wt_policy_act(NULL, &s, actions, FLOATS, &e), actions);
  ACT("act: NULL step", WT_ERROR_NULL, NULL, FLOATS);
  EXPECT("act: NULL actions", WT_ERROR_NULL, wt_policy_act(p, &s, NULL, FLOATS, &e), NULL);
  ACT("act: buffer one float short", WT_ERROR_BUFFER_TOO_SMALL, &s, FLOATS - 1);

  s = step_for(0);
  s.instruction = "\xff\xfe not UTF-8";
  ACT("act: instruction not UTF-8", WT_ERROR_ARGUMENT, &s, FLOATS);
  s = step_for(0);
  s.instruction = NULL;
  ACT("act: NULL instruction", WT_ERROR_NULL, &s, FLOATS);
  s = step_for(0);
  s.view_count = 1;
  ACT("act: one view for two cameras", WT_ERROR_INPUT, &s, FLOATS);
  s = step_for(0);
  s.views = NULL;
  ACT("act: NULL views with a count", WT_ERROR_NULL, &s, FLOATS);
  wt_view bad[2] = {views[0], views[1]};
  bad[1].row_stride = bad[1].width * 3 - 1;
  s = step_for(0);
  s.views = bad;
  ACT("act: row stride shorter than a row", WT_ERROR_ARGUMENT, &s, FLOATS);
  bad[1] = views[1];
  bad[1].data = NULL;
  ACT("act: view with NULL data", WT_ERROR_NULL, &s, FLOATS);
  bad[1] = views[1];
  bad[1].width = 0;
  ACT("act: view of width 0", WT_ERROR_ARGUMENT, &s, FLOATS);
  bad[1] = views[1];
  bad[1].height = 0x7fffffffu;
  ACT("act: view too tall", WT_ERROR_ARGUMENT, &s, FLOATS);
  s = step_for(0);
  s.state_len = 6;
  ACT("act: state of 6 values for 7", WT_ERROR_INPUT, &s, FLOATS);
  s = step_for(0);
  s.state = NULL;
  s.state_len = 0;
  ACT("act: no state for a state encoder", WT_ERROR_INPUT, &s, FLOATS);
  s = step_for(0);
  s.skip_state = true;
  ACT("act: state and skip_state", WT_ERROR_ARGUMENT, &s, FLOATS);
  float nan_state[7] = {0, 0, NAN, 0, 0, 0, 0};
  s = step_for(0);
  s.state = nan_state;
  ACT("act: NaN in the state", WT_ERROR_INPUT, &s, FLOATS);
  float noise[FLOATS + 1] = {0};
  s = step_for(0);
  s.noise = noise;
  s.noise_len = FLOATS + 1;
  ACT("act: noise of 57 values for 8 x 7", WT_ERROR_INPUT, &s, FLOATS);
  s.noise = NULL;
  s.noise_len = FLOATS;
  ACT("act: NULL noise with a length", WT_ERROR_NULL, &s, FLOATS);
  s = step_for(0);
  s.unnorm_key = "no_such_dataset";
  ACT("act: unknown unnorm_key", WT_ERROR_INPUT, &s, FLOATS);
  s = step_for(0);
  s.unnorm_key = "\xc3\x28";
  ACT("act: unnorm_key not UTF-8", WT_ERROR_ARGUMENT, &s, FLOATS);

  /* Real-time chunking: bad previous actions are refused naming their field. */
  float prev[FLOATS] = {0};
  s = step_for(0);
  s.prev_actions = prev;
  s.prev_actions_len = 8;
  ACT("act: prev_actions not whole rows", WT_ERROR_INPUT, &s, FLOATS);
  s.prev_actions = NULL;
  ACT("act: NULL prev_actions with a length", WT_ERROR_NULL, &s, FLOATS);
  s.prev_actions = prev;
  s.prev_actions_len = 3 * 7;
  s.prefix_horizon = 4;
  ACT("act: prefix horizon past the rows given", WT_ERROR_INPUT, &s, FLOATS);
  s.prefix_horizon = 0;
  s.prefix_schedule = "cosine";
  ACT("act: unknown prefix schedule", WT_ERROR_ARGUMENT, &s, FLOATS);
  s.prefix_schedule = NULL;
  s.max_guidance = -1;
  ACT("act: negative max_guidance", WT_ERROR_INPUT, &s, FLOATS);

  /* A NULL error pointer: the status alone. */
  poison(actions);
  st = wt_policy_act(p, NULL, actions, FLOATS, NULL);
  CHECK(st == WT_ERROR_NULL, "act with error NULL: status %d", (int)st);
  CHECK(isnan(actions[0]), "act with error NULL: the actions buffer was written");
  CHECK(strcmp(wt_error_message(NULL), "(no error)") == 0 && wt_error_status(NULL) == WT_OK, "NULL error object");

  /* Timings, info, getters. */
  double ms = -1;
  EXPECT("timing: unknown name", WT_ERROR_UNAVAILABLE, wt_policy_timing(p, "warp_ms", &ms, &e), NULL);
  CHECK(ms == -1, "timing: ms written on failure");
  EXPECT("timing: NULL name", WT_ERROR_NULL, wt_policy_timing(p, NULL, &ms, &e), NULL);
  EXPECT("timing: NULL ms", WT_ERROR_NULL, wt_policy_timing(p, "infer_ms", NULL, &e), NULL);
  EXPECT("timing: NULL policy", WT_ERROR_NULL, wt_policy_timing(NULL, "infer_ms", &ms, &e), NULL);
  EXPECT("info: NULL info", WT_ERROR_NULL, wt_policy_info(p, NULL, &e), NULL);
  wt_info info;
  EXPECT("info: NULL policy", WT_ERROR_NULL, wt_policy_info(NULL, &info, &e), NULL);
  CHECK(wt_policy_camera(p, 2) == NULL && wt_policy_camera(NULL, 0) == NULL, "camera out of range");
  CHECK(wt_policy_dataset(p, 1000) == NULL, "dataset out of range");
  CHECK(wt_policy_architecture(NULL) == NULL && wt_policy_adapter(NULL) == NULL, "getters of NULL");

  /* Prepare. */
  wt_view_size one = {64, 48};
  EXPECT("prepare: one size for two cameras", WT_ERROR_INPUT, wt_policy_prepare(p, &one, 1, &e), NULL);
  EXPECT("prepare: NULL sizes with a count", WT_ERROR_NULL, wt_policy_prepare(p, NULL, 2, &e), NULL);

  /* Opening. */
  wt_policy *q = NULL;
  EXPECT("open: no such package", WT_ERROR_RUNTIME, wt_policy_open("/nonexistent/policy", NULL, &q, &e), NULL);
  CHECK(q == NULL, "open: handle written on failure");
  EXPECT("open: path not UTF-8", WT_ERROR_ARGUMENT, wt_policy_open("/tmp/\xff", NULL, &q, &e), NULL);
  EXPECT("open: NULL handle pointer", WT_ERROR_NULL, wt_policy_open(package, NULL, NULL, &e), NULL);
  wt_open_options o = {0};
  o.max_instruction_tokens = 100000;
  EXPECT("open: 100000 instruction tokens", WT_ERROR_ARGUMENT, wt_policy_open(package, &o, &q, &e), NULL);
  o.max_instruction_tokens = 0;
  o.dtype = "f8";
  EXPECT("open: dtype f8", WT_ERROR_ARGUMENT, wt_policy_open(package, &o, &q, &e), NULL);
  o.dtype = NULL;
  o.view_sizes = &one;
  o.view_count = 1;
  EXPECT("open: one view size for two cameras", WT_ERROR_INPUT, wt_policy_open(package, &o, &q, &e), NULL);
  o.view_sizes = NULL;
  o.view_count = 3;
  EXPECT("open: NULL view sizes with a count", WT_ERROR_NULL, wt_policy_open(package, &o, &q, &e), NULL);
  o.view_count = 0;
  o.adapter = "no adapter is called this";
  EXPECT("open: unknown adapter", WT_ERROR_RUNTIME, wt_policy_open(package, &o, &q, &e), NULL);

  /* Images. */
  wt_image *img = NULL;
  EXPECT("image: no such file", WT_ERROR_ARGUMENT, wt_image_load("/nonexistent.png", &img, &e), NULL);
  EXPECT("image: NULL path", WT_ERROR_NULL, wt_image_load(NULL, &img, &e), NULL);
  EXPECT("image: not an image", WT_ERROR_ARGUMENT, wt_image_load(package, &img, &e), NULL);
  CHECK(img == NULL, "image: handle written on failure");
  wt_view none = wt_image_view(NULL);
  CHECK(none.data == NULL && none.width == 0, "view of a NULL image");
  wt_image_free(NULL);
  wt_policy_close(NULL);
  wt_error_free(NULL);
#undef ACT
#undef EXPECT
}

int main(int argc, char **argv) {
  if (argc != 5) {
    fprintf(stderr, "usage: stress PACKAGE VIEW0.png VIEW1.png OPENS\n");
    return 2;
  }
  package = argv[1];
  int opens = atoi(argv[4]);
  wt_image *images[2];
  for (int i = 0; i < 2; i++) {
    wt_error *e = NULL;
    if (wt_image_load(argv[2 + i], &images[i], &e) != WT_OK) {
      fprintf(stderr, "%s\n", wt_error_message(e));
      return 1;
    }
    views[i] = wt_image_view(images[i]);
  }

  /* 1. Open and close. */
  for (int i = 0; i < opens; i++) wt_policy_close(open_policy());
  printf("opened and closed %d times\n", opens);

  /* The single-threaded chunks, and a padded copy of view 1 must give the same chunk. */
  wt_policy *p = open_policy();
  wt_info info;
  CHECK(wt_policy_info(p, &info, NULL) == WT_OK && info.action_horizon * info.action_dim == FLOATS &&
            info.camera_count == 2 && info.state_dim == 7 && info.random_weights,
        "info of the tiny package");
  for (uint64_t k = 0; k < STEPS; k++) {
    wt_step s = step_for(k);
    CHECK(wt_policy_act(p, &s, want[k], FLOATS, NULL) == WT_OK, "step %d", (int)k);
  }
  size_t stride = views[1].width * 3 + 13;
  uint8_t *padded = malloc(stride * views[1].height);
  memset(padded, 0xAB, stride * views[1].height);
  for (uint32_t r = 0; r < views[1].height; r++)
    memcpy(padded + r * stride, views[1].data + r * views[1].row_stride, views[1].width * 3);
  wt_view strided[2] = {views[0], {padded, views[1].height, views[1].width, stride}};
  wt_step s = step_for(0);
  s.views = strided;
  float got[FLOATS];
  CHECK(wt_policy_act(p, &s, got, FLOATS, NULL) == WT_OK && memcmp(got, want[0], sizeof got) == 0,
        "a padded row stride gives the packed view's chunk");
  free(padded);
  double ms = 0;
  CHECK(wt_policy_timing(p, "infer_ms", &ms, NULL) == WT_OK && ms > 0, "infer_ms after a step");

  /* Real-time chunking: guided towards seed 0's chunk shifted by 0.5, the first two rows land far
   * closer to that target than the plain chunk of seed 1 (the step's own noise) does. */
  float target[FLOATS], guided[FLOATS];
  for (int i = 0; i < FLOATS; i++) target[i] = want[0][i] + 0.5f;
  s = step_for(1);
  s.prev_actions = target;
  s.prev_actions_len = 6 * 7;
  s.inference_delay = 2;
  s.prefix_schedule = "linear";
  CHECK(wt_policy_act(p, &s, guided, FLOATS, NULL) == WT_OK, "a guided step");
  double gap_guided = 0, gap_plain = 0;
  for (int i = 0; i < 2 * 7; i++) {
    gap_guided = fmax(gap_guided, fabs((double)guided[i] - target[i]));
    gap_plain = fmax(gap_plain, fabs((double)want[1][i] - target[i]));
  }
  CHECK(gap_guided < 0.2 * gap_plain, "guided rows %g from the target, plain %g", gap_guided, gap_plain);
  printf("a guided step: rows 0..1 %.4f from the target (plain %.4f)\n", gap_guided, gap_plain);

  /* 2. Two threads on two handles, two on one shared handle. */
  wt_policy *a = open_policy(), *b = open_policy();
  pthread_t t[4];
  pthread_create(&t[0], NULL, stepper, a);
  pthread_create(&t[1], NULL, stepper, b);
  pthread_create(&t[2], NULL, stepper, p);
  pthread_create(&t[3], NULL, stepper, p);
  for (int i = 0; i < 4; i++) pthread_join(t[i], NULL);
  wt_policy_close(a);
  wt_policy_close(b);
  printf("four threads stepped three handles\n");

  /* 3. A batch: every row is its seed's chunk alone, to within the engine's f32 bound (2e-5 of the
   * chunk's RMS: the stacked rows may change the order of some f32 sums). */
  wt_step batch[STEPS + 1];
  for (int k = 0; k < STEPS; k++) batch[k] = step_for((uint64_t)k);
  float rows[STEPS + 1][FLOATS];
  wt_status statuses[STEPS + 1];
  CHECK(wt_policy_act_batch(p, batch, STEPS, &rows[0][0], STEPS * FLOATS, statuses, NULL) == WT_OK, "batch of %d", STEPS);
  for (int k = 0; k < STEPS; k++) {
    double rms = 0, worst = 0;
    for (int i = 0; i < FLOATS; i++) rms += (double)want[k][i] * want[k][i];
    rms = sqrt(rms / FLOATS);
    for (int i = 0; i < FLOATS; i++) worst = fmax(worst, fabs((double)rows[k][i] - want[k][i]));
    CHECK(statuses[k] == WT_OK && worst <= 2e-5 * rms, "batch row %d: %g from its chunk alone (rms %g)", k, worst, rms);
  }
  /* A bad row fails alone, with its own status; the others are still written. */
  batch[STEPS] = step_for(0);
  batch[STEPS].state_len = 6;
  for (int k = 0; k <= STEPS; k++)
    for (int i = 0; i < FLOATS; i++) rows[k][i] = NAN;
  wt_error *be = NULL;
  wt_status bs = wt_policy_act_batch(p, batch, STEPS + 1, &rows[0][0], (STEPS + 1) * FLOATS, statuses, &be);
  CHECK(bs == WT_ERROR_INPUT && statuses[STEPS] == WT_ERROR_INPUT && strstr(wt_error_message(be), "step 3:") != NULL,
        "batch with a bad row: %d, %s", (int)bs, wt_error_message(be));
  wt_error_free(be);
  CHECK(isnan(rows[STEPS][0]) && !isnan(rows[0][0]) && statuses[0] == WT_OK, "the bad row alone fails");
  be = NULL;
  bs = wt_policy_act_batch(p, batch, STEPS, &rows[0][0], STEPS * FLOATS - 1, NULL, &be);
  CHECK(bs == WT_ERROR_BUFFER_TOO_SMALL, "batch into a short buffer: %d (%s)", (int)bs, wt_error_message(be));
  wt_error_free(be);
  be = NULL;
  bs = wt_policy_act_batch(p, batch, 0, &rows[0][0], STEPS * FLOATS, NULL, &be);
  CHECK(bs == WT_ERROR_ARGUMENT, "a batch of 0: %d (%s)", (int)bs, wt_error_message(be));
  wt_error_free(be);
  printf("a batch of %d matched its rows alone\n", STEPS);

  /* 4. Error paths. */
  error_paths(p);
  wt_policy_close(p);
  for (int i = 0; i < 2; i++) wt_image_free(images[i]);
  if (failures) {
    fprintf(stderr, "%d check(s) failed\n", failures);
    return 1;
  }
  printf("all checks passed\n");
  return 0;
}
