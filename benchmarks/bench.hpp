// nrslam_bench harness: suites register themselves (NRSLAM_BENCH_SUITE), run on every requested
// backend, and add records; the harness prints a table and writes the JSON
//   {"machine": {cpu, threads, gpu}, "results": [{suite, case, backend, device, items, median_ms,
//    min_ms, max_ms, repeats, items_per_s, metrics{}}]}
#pragma once

#include <algorithm>
#include <chrono>
#include <functional>
#include <string>
#include <utility>
#include <variant>
#include <vector>

#include "nrslam/nrslam.hpp"

namespace nrslam::bench {

using MetricValue = std::variant<double, std::string, bool>;

struct Record {
  std::string suite;
  std::string case_name;
  std::string backend;  // "cpu" or "cuda": what actually ran the measured work
  std::string device;   // "cpu (2 threads)" or the GPU name
  double items = 0;     // work items per repetition (points, pixels, matches, ...)
  std::vector<double> samples_ms;
  std::vector<std::pair<std::string, MetricValue>> metrics;

  void Metric(std::string key, MetricValue v) { metrics.emplace_back(std::move(key), std::move(v)); }
  double median_ms() const;
  double min_ms() const;
  double max_ms() const;
};

struct SuiteEnv {
  bool quick = false;
  std::vector<Context> contexts;  // one per requested and available backend, CPU first
  std::string data_dir;           // NRSLAM_DATA_DIR or the configured default ("" if absent)
};

class Reporter {
 public:
  void Add(Record r);
  const std::vector<Record>& records() const { return records_; }

 private:
  std::vector<Record> records_;
};

using SuiteFn = void (*)(const SuiteEnv&, Reporter&);

struct Suite {
  std::string name;
  std::string description;
  SuiteFn fn;
};
std::vector<Suite>& Registry();
struct SuiteRegistrar {
  SuiteRegistrar(const char* name, const char* description, SuiteFn fn) { Registry().push_back({name, description, fn}); }
};

// Runs f() `warmup` times, then `repeats` times, synchronising ctx after each call; returns ms.
std::vector<double> TimeRepeated(const Context& ctx, int warmup, int repeats, const std::function<void()>& f);

// Aborts the suite run with a message when a library call fails (benchmarks must not time garbage).
void Check(const Status& s, const char* what);
template <typename T>
T Check(Expected<T> e, const char* what) {
  Check(e.status(), what);
  return std::move(e).value();
}

}  // namespace nrslam::bench

#define NRSLAM_BENCH_CAT_(a, b) a##b
#define NRSLAM_BENCH_CAT(a, b) NRSLAM_BENCH_CAT_(a, b)
// Registers a suite; the object lives in the nrslam_bench executable itself (never a static
// library), so the linker keeps it.
#define NRSLAM_BENCH_SUITE(name, description, fn) \
  static ::nrslam::bench::SuiteRegistrar NRSLAM_BENCH_CAT(nrslam_suite_, __LINE__)(name, description, fn)
