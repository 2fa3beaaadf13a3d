// A fixed-rate robot control loop on libworldtokens through the C++17 wrapper: the control
// thread executes one action per period from the current chunk while a second thread computes
// the next chunk from the latest observation, started as the current one begins. When a chunk
// runs out before the next is ready, that period is a deadline miss (the robot holds its last
// action). Prints each chunk's latency and a summary.
//
//   cmake -S . -B build -DCMAKE_PREFIX_PATH=<install prefix> && cmake --build build
//   build/controller [--model PATH] [--hz 10] [--chunks 6] [--image A.png --image B.png ...]
//
// Without --model: the built-in `small` random-weight policy. Without --image: synthetic frames
// (a gradient that moves each chunk), 224 × 224, one per camera. A real controller would read its
// cameras and joint encoders where `observe` is, and send `act` to the robot.
#include <worldtokens.hpp>

#include <algorithm>
#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

using clock_type = std::chrono::steady_clock;

struct args {
  std::optional<std::string> model;
  double hz = 10.0;
  int chunks = 6;
  std::vector<std::string> images;
  std::string instruction = "put the black bowl on the plate";
};

static args parse(int argc, char **argv) {
  args a;
  for (int i = 1; i + 1 < argc; i += 2) {
    std::string flag = argv[i], value = argv[i + 1];
    if (flag == "--model") a.model = value;
    else if (flag == "--hz") a.hz = std::atof(value.c_str());
    else if (flag == "--chunks") a.chunks = std::atoi(value.c_str());
    else if (flag == "--image") a.images.push_back(value);
    else if (flag == "--instruction") a.instruction = value;
    else throw std::runtime_error("unknown flag " + flag);
  }
  if (argc % 2 == 0) throw std::runtime_error(std::string(argv[argc - 1]) + " needs a value");
  if (!(a.hz > 0) || a.chunks < 1) throw std::runtime_error("--hz must be positive and --chunks at least 1");
  return a;
}

// The camera frames of one observation (synthetic, or the given files).
struct camera {
  std::vector<wt::image> files;
  std::vector<std::vector<std::uint8_t>> synthetic;
  std::vector<wt_view> views;

  camera(const std::vector<std::string> &paths, std::size_t cameras) {
    for (const auto &p : paths) files.emplace_back(p);
    if (files.empty()) synthetic.assign(cameras, std::vector<std::uint8_t>(224 * 224 * 3));
    observe(0);
  }
  // A new frame per camera (a real controller grabs its cameras here).
  void observe(int tick) {
    views.clear();
    for (const auto &f : files) views.push_back(f.view());
    for (std::size_t c = 0; c < synthetic.size(); c++) {
      auto &px = synthetic[c];
      for (std::size_t i = 0; i < px.size(); i++) px[i] = static_cast<std::uint8_t>((i / 3 + 7 * tick + 50 * c) % 251);
      views.push_back(wt_view{px.data(), 224, 224, 224 * 3});
    }
  }
};

int main(int argc, char **argv) try {
  args a = parse(argc, argv);
  if (wt::abi_version() != WT_ABI_VERSION) throw std::runtime_error("libworldtokens's ABI differs from the header's");
  wt::policy policy(a.model);
  wt_info info = policy.info();
  // Compile for the frames' sizes now, so the first control period does not pay the compile.
  camera cam(a.images, info.camera_count);
  std::vector<wt_view_size> sizes;
  for (const auto &v : cam.views) sizes.push_back(wt_view_size{v.width, v.height});
  policy.prepare(sizes);
  std::printf("%s policy on %s: chunk %zu x %zu, %zu camera(s), %.1f Hz\n", policy.architecture().c_str(),
              policy.adapter().c_str(), info.action_horizon, info.action_dim, info.camera_count, a.hz);
  std::vector<float> state(info.state_dim, 0.0f);

  // The planner thread: computes a chunk whenever the control thread asks for one.
  std::mutex m;
  std::condition_variable cv;
  bool wanted = false, ready = false, stop = false;
  std::vector<float> next;
  std::vector<double> latencies;
  std::string failure;
  int tick = 0;
  auto request = [&] {
    std::lock_guard<std::mutex> g(m);
    cam.observe(tick);
    wanted = true;
    cv.notify_all();
  };
  std::thread planner([&] {
    std::unique_lock<std::mutex> lock(m);
    for (std::uint64_t k = 0;; k++) {
      cv.wait(lock, [&] { return wanted || stop; });
      if (stop) return;
      wanted = false;
      wt::step s;
      s.views = cam.views;
      s.instruction = a.instruction;
      s.state = state;
      s.seed = k;
      lock.unlock();
      auto t0 = clock_type::now();
      std::vector<float> chunk;
      try {
        chunk = policy.act(s);
      } catch (const wt::error &e) {
        lock.lock();
        failure = e.what();
        ready = true;
        cv.notify_all();
        return;
      }
      double ms = std::chrono::duration<double, std::milli>(clock_type::now() - t0).count();
      lock.lock();
      latencies.push_back(ms);
      next = std::move(chunk);
      ready = true;
      cv.notify_all();
    }
  });

  // The first chunk: wait for it (the robot has not started moving).
  request();
  {
    std::unique_lock<std::mutex> lock(m);
    cv.wait(lock, [&] { return ready; });
  }
  auto period = std::chrono::duration_cast<clock_type::duration>(std::chrono::duration<double>(1.0 / a.hz));
  std::vector<float> current;
  std::size_t index = info.action_horizon; // no chunk yet: take the first at the first tick
  int executed = 0, misses = 0;
  auto release = clock_type::now();
  while (executed < a.chunks) {
    if (index == info.action_horizon) {
      std::unique_lock<std::mutex> lock(m);
      if (!failure.empty()) break;
      if (ready) {
        current = std::move(next);
        ready = false;
        index = 0;
        executed++;
        std::printf("chunk %d: computed in %.1f ms, first action %.4f\n", executed, latencies.back(), current[0]);
        lock.unlock();
        if (executed < a.chunks) request(); // plan the next while this one runs
      } else {
        misses++; // the chunk ran out: hold the last action this period
      }
    }
    if (index < info.action_horizon) {
      // Send current[index * action_dim ...] to the robot here.
      index++;
    }
    tick++;
    release += period;
    std::this_thread::sleep_until(release);
  }
  {
    std::lock_guard<std::mutex> g(m);
    stop = true;
    cv.notify_all();
  }
  planner.join();
  if (!failure.empty()) throw std::runtime_error(failure);
  std::sort(latencies.begin(), latencies.end());
  std::printf("%d chunks, %d control periods at %.1f Hz: chunk latency median %.1f ms, max %.1f ms; %d deadline miss(es)\n",
              executed, tick, a.hz, latencies[latencies.size() / 2], latencies.back(), misses);
  return 0;
} catch (const std::exception &e) {
  std::fprintf(stderr, "controller: %s\n", e.what());
  return 1;
}
