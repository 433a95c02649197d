// nrslam_bench [--suite NAME]... [--backend cpu|cuda|all] [--quick] [--json FILE] [--threads N] [--list]
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <sstream>
#include <stdexcept>

#include "bench.hpp"

namespace nrslam::bench {

std::vector<Suite>& Registry() {
  static std::vector<Suite> suites;
  return suites;
}

namespace {
std::vector<double> Sorted(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v;
}
}  // namespace

double Record::median_ms() const {
  if (samples_ms.empty()) return 0;
  auto s = Sorted(samples_ms);
  const std::size_t n = s.size();
  return n % 2 ? s[n / 2] : 0.5 * (s[n / 2 - 1] + s[n / 2]);
}
double Record::min_ms() const { return samples_ms.empty() ? 0 : *std::min_element(samples_ms.begin(), samples_ms.end()); }
double Record::max_ms() const { return samples_ms.empty() ? 0 : *std::max_element(samples_ms.begin(), samples_ms.end()); }

void Reporter::Add(Record r) {
  const double med = r.median_ms();
  std::printf("%-10s %-28s %-5s %10.4f ms  (min %.4f, max %.4f, n=%zu)  %12.4g items/s", r.suite.c_str(),
              r.case_name.c_str(), r.backend.c_str(), med, r.min_ms(), r.max_ms(), r.samples_ms.size(),
              med > 0 ? r.items / (med * 1e-3) : 0.0);
  for (const auto& [k, v] : r.metrics) {
    if (std::holds_alternative<double>(v)) std::printf("  %s=%.4g", k.c_str(), std::get<double>(v));
    else if (std::holds_alternative<bool>(v)) std::printf("  %s=%s", k.c_str(), std::get<bool>(v) ? "true" : "false");
    else std::printf("  %s=%s", k.c_str(), std::get<std::string>(v).c_str());
  }
  std::printf("\n");
  std::fflush(stdout);
  records_.push_back(std::move(r));
}

std::vector<double> TimeRepeated(const Context& ctx, int warmup, int repeats, const std::function<void()>& f) {
  for (int i = 0; i < warmup; ++i) {
    f();
    Check(ctx.Synchronize(), "synchronize");
  }
  std::vector<double> ms;
  ms.reserve(repeats);
  for (int i = 0; i < repeats; ++i) {
    const auto t0 = std::chrono::steady_clock::now();
    f();
    Check(ctx.Synchronize(), "synchronize");
    ms.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
  }
  return ms;
}

void Check(const Status& s, const char* what) {
  if (!s.ok()) throw std::runtime_error(std::string(what) + ": " + s.ToString());
}

namespace {

std::string JsonString(const std::string& s) {
  std::string o = "\"";
  for (char c : s) {
    switch (c) {
      case '"': o += "\\\""; break;
      case '\\': o += "\\\\"; break;
      case '\n': o += "\\n"; break;
      case '\t': o += "\\t"; break;
      default:
        if (static_cast<unsigned char>(c) < 0x20) {
          char buf[8];
          std::snprintf(buf, sizeof buf, "\\u%04x", c);
          o += buf;
        } else {
          o += c;
        }
    }
  }
  return o + "\"";
}

std::string JsonNumber(double v) {
  if (!std::isfinite(v)) return "null";
  std::ostringstream os;
  os.precision(9);
  os << v;
  return os.str();
}

std::string CpuModel() {
  std::ifstream f("/proc/cpuinfo");
  std::string line;
  while (std::getline(f, line))
    if (line.rfind("model name", 0) == 0) {
      auto p = line.find(':');
      if (p != std::string::npos) return line.substr(p + 2);
    }
  return "unknown";
}

void WriteJson(const std::string& path, const std::vector<Record>& records, int threads, const std::string& gpu) {
  std::ofstream f(path);
  if (!f) throw std::runtime_error("cannot write " + path);
  f << "{\n  \"machine\": {\"cpu\": " << JsonString(CpuModel()) << ", \"threads\": " << threads
    << ", \"gpu\": " << (gpu.empty() ? "null" : JsonString(gpu)) << "},\n  \"results\": [";
  for (std::size_t i = 0; i < records.size(); ++i) {
    const Record& r = records[i];
    const double med = r.median_ms();
    f << (i ? ",\n" : "\n") << "    {\"suite\": " << JsonString(r.suite) << ", \"case\": " << JsonString(r.case_name)
      << ", \"backend\": " << JsonString(r.backend) << ", \"device\": " << JsonString(r.device)
      << ", \"items\": " << JsonNumber(r.items) << ", \"median_ms\": " << JsonNumber(med)
      << ", \"min_ms\": " << JsonNumber(r.min_ms()) << ", \"max_ms\": " << JsonNumber(r.max_ms())
      << ", \"repeats\": " << r.samples_ms.size()
      << ", \"items_per_s\": " << JsonNumber(med > 0 ? r.items / (med * 1e-3) : 0.0) << ", \"metrics\": {";
    for (std::size_t m = 0; m < r.metrics.size(); ++m) {
      const auto& [k, v] = r.metrics[m];
      f << (m ? ", " : "") << JsonString(k) << ": ";
      if (std::holds_alternative<double>(v)) f << JsonNumber(std::get<double>(v));
      else if (std::holds_alternative<bool>(v)) f << (std::get<bool>(v) ? "true" : "false");
      else f << JsonString(std::get<std::string>(v));
    }
    f << "}}";
  }
  f << "\n  ]\n}\n";
}

int Usage(int code) {
  std::printf(
      "usage: nrslam_bench [--suite NAME]... [--backend cpu|cuda|all] [--quick] [--json FILE] [--threads N] [--list]\n"
      "  --suite NAME   run this suite (repeatable; default: all suites)\n"
      "  --backend B    cpu, cuda or all (default all: every backend this machine can run)\n"
      "  --quick        fewer repetitions and smaller inputs where a suite offers them\n"
      "  --json FILE    write the results as JSON\n"
      "  --threads N    CPU threads (default NRSLAM_NUM_THREADS, else all cores)\n"
      "  --list         list the suites\n");
  return code;
}

}  // namespace
}  // namespace nrslam::bench

int main(int argc, char** argv) {
  using namespace nrslam;
  using namespace nrslam::bench;
  std::vector<std::string> suites;
  std::string backend = "all", json;
  bool quick = false;
  int threads = 0;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto next = [&]() -> std::string {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "nrslam_bench: %s needs a value\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "--suite") suites.push_back(next());
    else if (a == "--backend") backend = next();
    else if (a == "--json") json = next();
    else if (a == "--threads") threads = std::atoi(next().c_str());
    else if (a == "--quick") quick = true;
    else if (a == "--list") {
      for (const auto& s : Registry()) std::printf("%-12s %s\n", s.name.c_str(), s.description.c_str());
      return 0;
    } else if (a == "--help" || a == "-h") return Usage(0);
    else {
      std::fprintf(stderr, "nrslam_bench: unknown argument '%s'\n", a.c_str());
      return Usage(2);
    }
  }
  for (const auto& s : suites) {
    bool found = false;
    for (const auto& r : Registry()) found |= r.name == s;
    if (!found) {
      std::fprintf(stderr, "nrslam_bench: unknown suite '%s' (see --list)\n", s.c_str());
      return 2;
    }
  }
  if (backend != "cpu" && backend != "cuda" && backend != "all") {
    std::fprintf(stderr, "nrslam_bench: --backend must be cpu, cuda or all (got '%s')\n", backend.c_str());
    return 2;
  }

  SuiteEnv env;
  env.quick = quick;
  std::string gpu;
  if (backend == "cpu" || backend == "all") {
    ContextOptions o;
    o.backend = BackendKind::kCpu;
    o.num_threads = threads;
    auto c = Context::Create(o);
    if (!c.ok()) {
      std::fprintf(stderr, "nrslam_bench: %s\n", c.status().ToString().c_str());
      return 1;
    }
    env.contexts.push_back(*c);
  }
  if (backend == "cuda" || backend == "all") {
    ContextOptions o;
    o.backend = BackendKind::kCuda;
    o.num_threads = threads;
    auto c = Context::Create(o);
    if (c.ok()) {
      env.contexts.push_back(*c);
      gpu = c->device_name();
    } else if (backend == "cuda") {
      std::fprintf(stderr, "nrslam_bench: %s\n", c.status().ToString().c_str());
      return 1;
    } else {
      std::printf("note: CUDA records skipped: %s\n", c.status().message().c_str());
    }
  }
  {
    std::string dir = NRSLAM_DEFAULT_DATA_DIR;
    if (const char* e = std::getenv("NRSLAM_DATA_DIR"); e && *e) dir = e;
    if (std::filesystem::is_directory(dir)) env.data_dir = dir;
  }
  const int cpu_threads = ResolveNumThreads(threads).ok() ? *ResolveNumThreads(threads) : 0;
  std::printf("%s\nCPU: %s, %d threads; GPU: %s%s\n", BuildSummary().c_str(), CpuModel().c_str(), cpu_threads,
              gpu.empty() ? "none" : gpu.c_str(), quick ? "; quick mode" : "");

  Reporter reporter;
  int failures = 0;
  for (const auto& s : Registry()) {
    if (!suites.empty() && std::find(suites.begin(), suites.end(), s.name) == suites.end()) continue;
    try {
      s.fn(env, reporter);
    } catch (const std::exception& e) {
      std::fprintf(stderr, "nrslam_bench: suite %s failed: %s\n", s.name.c_str(), e.what());
      ++failures;
    }
  }
  if (!json.empty()) {
    try {
      WriteJson(json, reporter.records(), cpu_threads, gpu);
      std::printf("wrote %s (%zu records)\n", json.c_str(), reporter.records().size());
    } catch (const std::exception& e) {
      std::fprintf(stderr, "nrslam_bench: %s\n", e.what());
      return 1;
    }
  }
  return failures ? 1 : 0;
}
