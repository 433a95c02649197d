#include <catch2/catch.hpp>

#include "nrslam/core/status.hpp"

using namespace nrslam;

TEST_CASE("Status carries code and message", "[core][status]") {
  Status ok;
  CHECK(ok.ok());
  CHECK(ok.ToString() == "ok");
  Status bad = InvalidArgument("x = -1: must be > 0");
  CHECK_FALSE(bad.ok());
  CHECK(bad.code() == StatusCode::kInvalidArgument);
  CHECK(bad.ToString() == "invalid_argument: x = -1: must be > 0");
  bad.Prepend("Foo::Bar");
  CHECK(bad.message() == "Foo::Bar: x = -1: must be > 0");
}

TEST_CASE("Expected holds a value or an error and throws Error on value()", "[core][status]") {
  Expected<int> v = 3;
  REQUIRE(v.ok());
  CHECK(*v == 3);
  CHECK(v.status().ok());
  Expected<int> e = NotFound("no such file: a.png");
  REQUIRE_FALSE(e.ok());
  CHECK(e.status().code() == StatusCode::kNotFound);
  try {
    (void)e.value();
    FAIL("value() did not throw");
  } catch (const Error& err) {
    CHECK(err.code() == StatusCode::kNotFound);
    CHECK(std::string(err.what()).find("a.png") != std::string::npos);
  }
  // An OK status without a value is a bug, reported as internal rather than a fake success.
  Expected<int> weird = Status::Ok();
  CHECK_FALSE(weird.ok());
  CHECK(weird.status().code() == StatusCode::kInternal);
}

namespace {
Status Fails() { return OutOfRange("index 9 of 3"); }
Status Propagates() {
  NRSLAM_RETURN_IF_ERROR(Fails());
  return Status::Ok();
}
}  // namespace

TEST_CASE("NRSLAM_RETURN_IF_ERROR propagates", "[core][status]") {
  CHECK(Propagates().code() == StatusCode::kOutOfRange);
}
