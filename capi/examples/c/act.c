/* One control step through libworldtokens's C ABI: prints the action chunk, one action per line
 * (the same actions `worldtokens act` prints for the same inputs and seed).
 *
 *   cc act.c $(pkg-config --cflags --libs worldtokens) -o act
 *   ./act [--model PATH] [--seed N] [--instruction TEXT] [--state v,v,...] --image A.png [--image B.png ...]
 *
 * Without --model it opens the built-in `small` random-weight policy. */
#include <worldtokens.h>

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define MAX_VIEWS 16

static int fail(wt_error *e) {
  fprintf(stderr, "act: %s (status %d)\n", wt_error_message(e), (int)wt_error_status(e));
  wt_error_free(e);
  return 1;
}

int main(int argc, char **argv) {
  const char *model = NULL, *instruction = "put the black bowl on the plate", *state_text = NULL;
  const char *images[MAX_VIEWS];
  size_t image_count = 0;
  unsigned long long seed = 0;
  for (int i = 1; i < argc; i++) {
    const char *flag = argv[i], *value = i + 1 < argc ? argv[i + 1] : NULL;
    if (value == NULL) {
      fprintf(stderr, "act: %s needs a value\n", flag);
      return 2;
    }
    if (strcmp(flag, "--model") == 0) model = value;
    else if (strcmp(flag, "--seed") == 0) seed = strtoull(value, NULL, 10);
    else if (strcmp(flag, "--instruction") == 0) instruction = value;
    else if (strcmp(flag, "--state") == 0) state_text = value;
    else if (strcmp(flag, "--image") == 0 && image_count < MAX_VIEWS) images[image_count++] = value;
    else {
      fprintf(stderr, "act: unknown or repeated flag %s\n", flag);
      return 2;
    }
    i++;
  }
  if (wt_abi_version() != WT_ABI_VERSION) {
    fprintf(stderr, "act: libworldtokens has ABI %u, this program was built for %u\n", wt_abi_version(), WT_ABI_VERSION);
    return 1;
  }

  wt_error *error = NULL;
  wt_policy *policy = NULL;
  if (wt_policy_open(model, NULL, &policy, &error) != WT_OK) return fail(error);
  wt_info info;
  if (wt_policy_info(policy, &info, &error) != WT_OK) return fail(error);
  fprintf(stderr, "%s policy, %zu camera(s), chunk %zu x %zu, on %s\n", wt_policy_architecture(policy),
          info.camera_count, info.action_horizon, info.action_dim, wt_policy_adapter(policy));

  wt_image *decoded[MAX_VIEWS];
  wt_view views[MAX_VIEWS];
  for (size_t i = 0; i < image_count; i++) {
    if (wt_image_load(images[i], &decoded[i], &error) != WT_OK) return fail(error);
    views[i] = wt_image_view(decoded[i]);
  }
  /* The state: comma-separated values. */
  size_t state_cap = 1;
  for (const char *c = state_text; c != NULL && *c != '\0'; c++) state_cap += *c == ',';
  float *state = calloc(state_cap, sizeof(float));
  size_t state_len = 0;
  for (const char *s = state_text; s != NULL && *s != '\0' && state_len < state_cap;) {
    char *end;
    state[state_len++] = strtof(s, &end);
    if (end == s) {
      fprintf(stderr, "act: --state takes comma-separated numbers, not `%s`\n", state_text);
      return 2;
    }
    s = *end == ',' ? end + 1 : end;
  }

  wt_step step = {0};
  step.views = views;
  step.view_count = image_count;
  step.instruction = instruction;
  step.state = state_text != NULL ? state : NULL;
  step.state_len = state_len;
  step.has_seed = true;
  step.seed = seed;
  size_t n = info.action_horizon * info.action_dim;
  float *actions = malloc(n * sizeof(float));
  int status = 0;
  if (wt_policy_act(policy, &step, actions, n, &error) != WT_OK) {
    status = fail(error);
  } else {
    for (size_t h = 0; h < info.action_horizon; h++) {
      for (size_t a = 0; a < info.action_dim; a++) printf(a ? " %.9g" : "%.9g", actions[h * info.action_dim + a]);
      printf("\n");
    }
    double ms;
    if (wt_policy_timing(policy, "infer_ms", &ms, NULL) == WT_OK) fprintf(stderr, "step: %.1f ms\n", ms);
  }
  free(actions);
  free(state);
  for (size_t i = 0; i < image_count; i++) wt_image_free(decoded[i]);
  wt_policy_close(policy);
  return status;
}
