// worldtokens.hpp: a header-only C++17 wrapper over libworldtokens's C ABI (worldtokens.h,
// docs/C_API.md). Handles are RAII (move-only, closed in their destructors) and failures throw
// wt::error, which carries the C status and message. Thread rules are the C ABI's: every method
// of one wt::policy but its destructor and move assignment may run on several threads at once.
#ifndef WORLDTOKENS_HPP
#define WORLDTOKENS_HPP

#include <worldtokens.h>

#include <cstddef>
#include <cstdint>
#include <optional>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace wt {

inline std::uint32_t abi_version() { return wt_abi_version(); }
inline std::string version() { return wt_version(); }

// A failed call: what() is the library's message, status() the C status code.
class error : public std::runtime_error {
public:
  error(wt_status status, const std::string &message) : std::runtime_error(message), status_(status) {}
  wt_status status() const noexcept { return status_; }

private:
  wt_status status_;
};

namespace detail {
// Throw the error a C call returned (freeing the C object).
inline void check(wt_status status, wt_error *e) {
  if (status == WT_OK) return;
  std::string message = wt_error_message(e);
  wt_error_free(e);
  throw error(status, message);
}
inline const char *c_str_or_null(const std::optional<std::string> &s) { return s ? s->c_str() : nullptr; }
} // namespace detail

// A contiguous run of T (C++17 has no std::span): from a pointer and a size, or from any
// container with data() and size() (std::vector, std::array, std::span in C++20).
template <class T> class span {
public:
  constexpr span() noexcept = default;
  constexpr span(T *data, std::size_t size) noexcept : data_(data), size_(size) {}
  template <class C, class = decltype(std::declval<C &>().data()), class = decltype(std::declval<C &>().size())>
  constexpr span(C &c) noexcept : data_(c.data()), size_(c.size()) {}
  constexpr T *data() const noexcept { return data_; }
  constexpr std::size_t size() const noexcept { return size_; }
  constexpr bool empty() const noexcept { return size_ == 0; }
  constexpr T &operator[](std::size_t i) const noexcept { return data_[i]; }
  constexpr T *begin() const noexcept { return data_; }
  constexpr T *end() const noexcept { return data_ + size_; }

private:
  T *data_ = nullptr;
  std::size_t size_ = 0;
};

// A decoded PNG or JPEG (wt_image_load): the same pixels `worldtokens act --image` sees.
class image {
public:
  explicit image(const std::string &path) {
    wt_error *e = nullptr;
    detail::check(wt_image_load(path.c_str(), &handle_, &e), e);
  }
  image(image &&o) noexcept : handle_(std::exchange(o.handle_, nullptr)) {}
  image &operator=(image &&o) noexcept {
    std::swap(handle_, o.handle_);
    return *this;
  }
  image(const image &) = delete;
  image &operator=(const image &) = delete;
  ~image() { wt_image_free(handle_); }
  // Valid while this image lives.
  wt_view view() const noexcept { return wt_image_view(handle_); }

private:
  wt_image *handle_ = nullptr;
};

// wt_open_options with owned strings. Defaults as the C ABI's zeros.
struct open_options {
  std::optional<std::string> adapter;
  bool software = false;
  std::optional<std::string> dtype;
  std::uint64_t seed = 0;
  std::uint32_t max_instruction_tokens = 0;
  // Compile for these view sizes before the constructor returns (one per camera).
  std::vector<wt_view_size> view_sizes;
};

// One step's input (wt_step): the spans must stay valid for the call.
struct step {
  span<const wt_view> views;
  std::string instruction;
  span<const float> state;
  bool skip_state = false;
  span<const float> noise;
  std::optional<std::uint64_t> seed;
  std::optional<std::string> unnorm_key;
  // Real-time chunking: the previous chunk's plan for this chunk's first K rows (K × A, robot
  // units); empty: a plain step. 0 for prefix_horizon and max_guidance: their defaults.
  span<const float> prev_actions;
  std::size_t inference_delay = 0;
  std::size_t prefix_horizon = 0;
  std::optional<std::string> prefix_schedule;
  float max_guidance = 0;
};

// A policy on its device (wt_policy).
class policy {
public:
  // The built-in `small` random-weight policy when path is empty (std::nullopt).
  explicit policy(const std::optional<std::string> &path = std::nullopt, const open_options &o = {}) {
    wt_open_options c = {};
    c.adapter = detail::c_str_or_null(o.adapter);
    c.software = o.software;
    c.dtype = detail::c_str_or_null(o.dtype);
    c.seed = o.seed;
    c.max_instruction_tokens = o.max_instruction_tokens;
    c.view_sizes = o.view_sizes.data();
    c.view_count = o.view_sizes.size();
    wt_error *e = nullptr;
    detail::check(wt_policy_open(detail::c_str_or_null(path), &c, &handle_, &e), e);
  }
  policy(policy &&o) noexcept : handle_(std::exchange(o.handle_, nullptr)) {}
  policy &operator=(policy &&o) noexcept {
    std::swap(handle_, o.handle_);
    return *this;
  }
  policy(const policy &) = delete;
  policy &operator=(const policy &) = delete;
  ~policy() { wt_policy_close(handle_); }

  // Compile the step for views of these sizes now (wt_policy_prepare).
  void prepare(span<const wt_view_size> view_sizes) {
    wt_error *e = nullptr;
    detail::check(wt_policy_prepare(handle_, view_sizes.data(), view_sizes.size(), &e), e);
  }

  wt_info info() const {
    wt_info i = {};
    wt_error *e = nullptr;
    detail::check(wt_policy_info(handle_, &i, &e), e);
    return i;
  }
  std::vector<std::string> cameras() const {
    std::vector<std::string> names;
    for (std::size_t i = 0; const char *n = wt_policy_camera(handle_, i); ++i) names.emplace_back(n);
    return names;
  }
  std::vector<std::string> datasets() const {
    std::vector<std::string> names;
    for (std::size_t i = 0; const char *n = wt_policy_dataset(handle_, i); ++i) names.emplace_back(n);
    return names;
  }
  std::string architecture() const { return wt_policy_architecture(handle_); }
  std::string adapter() const { return wt_policy_adapter(handle_); }

  // One step into a caller's buffer of at least action_horizon × action_dim floats.
  void act(const step &s, span<float> actions) {
    wt_step c = to_c(s);
    wt_error *e = nullptr;
    detail::check(wt_policy_act(handle_, &c, actions.data(), actions.size(), &e), e);
  }
  // The C form of a step (borrowing its spans and strings).
  static wt_step to_c(const step &s) {
    wt_step c = {};
    c.views = s.views.data();
    c.view_count = s.views.size();
    c.instruction = s.instruction.c_str();
    c.state = s.state.empty() ? nullptr : s.state.data();
    c.state_len = s.state.size();
    c.skip_state = s.skip_state;
    c.noise = s.noise.empty() ? nullptr : s.noise.data();
    c.noise_len = s.noise.size();
    c.has_seed = s.seed.has_value();
    c.seed = s.seed.value_or(0);
    c.unnorm_key = detail::c_str_or_null(s.unnorm_key);
    c.prev_actions = s.prev_actions.empty() ? nullptr : s.prev_actions.data();
    c.prev_actions_len = s.prev_actions.size();
    c.inference_delay = s.inference_delay;
    c.prefix_horizon = s.prefix_horizon;
    c.prefix_schedule = detail::c_str_or_null(s.prefix_schedule);
    c.max_guidance = s.max_guidance;
    return c;
  }
  // One step into a new vector (action_horizon × action_dim floats, row by row).
  std::vector<float> act(const step &s) {
    wt_info i = info();
    std::vector<float> actions(i.action_horizon * i.action_dim);
    act(s, actions);
    return actions;
  }
  // Several steps at once (wt_policy_act_batch): those of one view geometry as one batched
  // step. Returns their chunks one after another (count × H × A floats); throws the first failed
  // step's error.
  std::vector<float> act_batch(const std::vector<step> &steps) {
    std::vector<wt_step> c(steps.size());
    for (std::size_t i = 0; i < steps.size(); i++) c[i] = to_c(steps[i]);
    wt_info i = info();
    std::vector<float> actions(steps.size() * i.action_horizon * i.action_dim);
    wt_error *e = nullptr;
    detail::check(wt_policy_act_batch(handle_, c.data(), c.size(), actions.data(), actions.size(), nullptr, &e), e);
    return actions;
  }
  // A timing of the last step by name ("infer_ms", "vision_ms", …), or nullopt when unavailable.
  std::optional<double> timing(const std::string &name) const {
    double ms = 0;
    wt_error *e = nullptr;
    wt_status s = wt_policy_timing(handle_, name.c_str(), &ms, &e);
    if (s == WT_ERROR_UNAVAILABLE) {
      wt_error_free(e);
      return std::nullopt;
    }
    detail::check(s, e);
    return ms;
  }
  wt_policy *get() const noexcept { return handle_; }

private:
  wt_policy *handle_ = nullptr;
};

} // namespace wt

#endif // WORLDTOKENS_HPP
