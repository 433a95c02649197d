#include <catch2/catch.hpp>
#include <cstdlib>
#include <optional>
#include <string>

#include "nrslam/nrslam.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {
using test::ScopedEnv;
bool HaveGpu() { return !ListCudaDevices().empty(); }
}  // namespace

TEST_CASE("backend names parse and print", "[core][backend]") {
  CHECK(*ParseBackendKind("auto") == BackendKind::kAuto);
  CHECK(*ParseBackendKind("CPU") == BackendKind::kCpu);
  CHECK(*ParseBackendKind("cuda") == BackendKind::kCuda);
  auto bad = ParseBackendKind("gpu");
  REQUIRE_FALSE(bad.ok());
  CHECK(bad.status().code() == StatusCode::kInvalidArgument);
  CHECK(bad.status().message().find("gpu") != std::string::npos);
  CHECK(ToString(BackendKind::kCuda) == "cuda");
}

TEST_CASE("explicit argument beats NRSLAM_BACKEND, which beats auto", "[core][backend]") {
  ScopedEnv env("NRSLAM_BACKEND", "cpu");
  CHECK(*ResolveBackend(std::nullopt) == BackendKind::kCpu);
  CHECK(*ResolveBackend(BackendKind::kCpu) == BackendKind::kCpu);
  {
    ScopedEnv e2("NRSLAM_BACKEND", "bogus");
    auto r = ResolveBackend(std::nullopt);
    REQUIRE_FALSE(r.ok());
    CHECK(r.status().message().find("NRSLAM_BACKEND") != std::string::npos);
    // An explicit argument does not even look at the variable.
    CHECK(*ResolveBackend(BackendKind::kCpu) == BackendKind::kCpu);
  }
  {
    ScopedEnv e3("NRSLAM_BACKEND", nullptr);
    const auto a = *ResolveBackend(std::nullopt);
    CHECK(a == (HaveGpu() ? BackendKind::kCuda : BackendKind::kCpu));
  }
}

TEST_CASE("a cuda request that cannot be met is an error with the reason", "[core][backend]") {
  if (HaveGpu()) {
    WARN("a CUDA device is visible: the unavailable-cuda path is not exercised here");
    return;
  }
  ScopedEnv env("NRSLAM_BACKEND", nullptr);
  auto r = ResolveBackend(BackendKind::kCuda);
  REQUIRE_FALSE(r.ok());
  CHECK(r.status().code() == StatusCode::kUnavailable);
  const std::string expected = IsCudaCompiled() ? "no CUDA device visible" : "built without CUDA";
  CHECK(r.status().message().find(expected) != std::string::npos);
  ContextOptions o;
  o.backend = BackendKind::kCuda;
  auto c = Context::Create(o);
  REQUIRE_FALSE(c.ok());
  CHECK(c.status().code() == StatusCode::kUnavailable);
  // Through the environment too, never a silent downgrade.
  ScopedEnv env2("NRSLAM_BACKEND", "cuda");
  CHECK_FALSE(Context::Create().ok());
}

TEST_CASE("CPU context reports what runs and honours the thread count", "[core][backend]") {
  ScopedEnv env("NRSLAM_BACKEND", nullptr);
  ContextOptions o;
  o.backend = BackendKind::kCpu;
  o.num_threads = 3;
  auto c = Context::Create(o);
  REQUIRE(c.ok());
  CHECK(c->backend() == BackendKind::kCpu);
  CHECK(c->backend_requested() == BackendKind::kCpu);
  CHECK(c->num_threads() == 3);
  CHECK(c->device_name().find("3 threads") != std::string::npos);
  CHECK(c->Synchronize().ok());
  o.num_threads = -1;
  auto bad = Context::Create(o);
  REQUIRE_FALSE(bad.ok());
  CHECK(bad.status().message().find("ContextOptions.num_threads") != std::string::npos);
}

TEST_CASE("NRSLAM_NUM_THREADS sets the default thread count", "[core][backend]") {
  {
    ScopedEnv env("NRSLAM_NUM_THREADS", "5");
    CHECK(*ResolveNumThreads(0) == 5);
    CHECK(*ResolveNumThreads(2) == 2);  // the API argument wins
    CHECK(Context::Cpu().num_threads() == 5);
  }
  for (const char* bad : {"0", "-2", "two", "3x"}) {
    ScopedEnv env("NRSLAM_NUM_THREADS", bad);
    auto r = ResolveNumThreads(0);
    REQUIRE_FALSE(r.ok());
    CHECK(r.status().message().find("NRSLAM_NUM_THREADS") != std::string::npos);
  }
  ScopedEnv env("NRSLAM_NUM_THREADS", nullptr);
  CHECK(*ResolveNumThreads(0) >= 1);
}

TEST_CASE("the CUDA pool keep size: option, NRSLAM_CUDA_POOL_KEEP_MB, default", "[core][backend]") {
  {
    ScopedEnv env("NRSLAM_CUDA_POOL_KEEP_MB", nullptr);
    CHECK(*ResolveCudaPoolKeepMb(-1) == 256);
    CHECK(*ResolveCudaPoolKeepMb(0) == 0);
    CHECK(*ResolveCudaPoolKeepMb(64) == 64);
  }
  {
    ScopedEnv env("NRSLAM_CUDA_POOL_KEEP_MB", "0");
    CHECK(*ResolveCudaPoolKeepMb(-1) == 0);
    CHECK(*ResolveCudaPoolKeepMb(32) == 32);  // the API argument wins
  }
  for (const char* bad : {"-1", "lots", "12MB", " 4"}) {
    ScopedEnv env("NRSLAM_CUDA_POOL_KEEP_MB", bad);
    auto r = ResolveCudaPoolKeepMb(-1);
    REQUIRE_FALSE(r.ok());
    CHECK(r.status().code() == StatusCode::kInvalidArgument);
    CHECK(r.status().message().find("NRSLAM_CUDA_POOL_KEEP_MB") != std::string::npos);
    // A CPU context does not consult it (Context::Create, which, unlike Context::Cpu, has no fallback).
    ContextOptions cpu;
    cpu.backend = BackendKind::kCpu;
    CHECK(Context::Create(cpu).ok());
  }
  auto r = ResolveCudaPoolKeepMb(-2);
  REQUIRE_FALSE(r.ok());
  CHECK(r.status().message().find("cuda_pool_keep_mb") != std::string::npos);
  ContextOptions o;
  o.backend = BackendKind::kCpu;
  o.cuda_pool_keep_mb = -5;
  auto bad = Context::Create(o);
  REQUIRE_FALSE(bad.ok());
  CHECK(bad.status().message().find("ContextOptions.cuda_pool_keep_mb") != std::string::npos);
}

TEST_CASE("device listing never throws and explains an empty list", "[core][backend]") {
  std::string why;
  const auto devs = ListCudaDevices(&why);
  if (devs.empty()) CHECK_FALSE(why.empty());
  for (const auto& d : devs) {
    CHECK_FALSE(d.name.empty());
    CHECK(d.total_memory_bytes > 0);
  }
}

TEST_CASE("Buffer moves data to and from the backend and grows without losing it", "[core][buffer]") {
  const Context ctx = Context::Cpu(2);
  std::vector<int> v = {1, 2, 3, 4};
  auto b = Buffer<int>::FromHost(ctx, v);
  REQUIRE(b.ok());
  CHECK(b->size() == 4);
  CHECK(b->memory() == MemoryKind::kHost);
  REQUIRE(b->Resize(1000).ok());
  auto h = b->ToHost();
  REQUIRE(h.ok());
  CHECK(h->size() == 1000);
  CHECK(std::vector<int>(h->begin(), h->begin() + 4) == v);
  const std::size_t cap = b->capacity();
  REQUIRE(b->Resize(10).ok());
  CHECK(b->capacity() == cap);  // never shrinks
  Buffer<int> moved = std::move(b).value();
  CHECK(moved.size() == 10);
  std::vector<int> small(3);
  CHECK(moved.Download(small).code() == StatusCode::kInvalidArgument);
  Buffer<int> empty;
  CHECK(empty.Resize(3).code() == StatusCode::kFailedPrecondition);
}
