#include "pinned_mat.hpp"

#include "nrslam/config.hpp"

#if NRSLAM_WITH_CUDA
#include "backends/backend_ops.hpp"
#endif

namespace nrslam {

#if NRSLAM_WITH_CUDA
namespace {

// Continuous allocations only (the steps OpenCV asks for are the dense ones); throwing makes
// cv::Mat::create fall back to the default allocator.
class PinnedAllocator final : public cv::MatAllocator {
 public:
  cv::UMatData* allocate(int dims, const int* sizes, int type, void* data0, size_t* step, cv::AccessFlag,
                         cv::UMatUsageFlags) const override {
    std::size_t total = CV_ELEM_SIZE(type);
    for (int i = dims - 1; i >= 0; --i) {
      if (step) {
        if (data0 && step[i] != cv::Mat::AUTO_STEP)
          total = step[i];
        else
          step[i] = total;
      }
      total *= static_cast<std::size_t>(sizes[i]);
    }
    void* data = data0;
    if (!data) {
      void* p = nullptr;
      if (!backends::cuda::AllocatePinned(total == 0 ? 1 : total, &p).ok())
        CV_Error(cv::Error::StsNoMem, "nrslam: no page-locked host memory");
      data = p;
    }
    auto* u = new cv::UMatData(this);
    u->data = u->origdata = static_cast<uchar*>(data);
    u->size = total;
    if (data0) u->flags |= cv::UMatData::USER_ALLOCATED;
    return u;
  }
  bool allocate(cv::UMatData* u, cv::AccessFlag, cv::UMatUsageFlags) const override { return u != nullptr; }
  void deallocate(cv::UMatData* u) const override {
    if (!u) return;
    if (!(u->flags & cv::UMatData::USER_ALLOCATED)) backends::cuda::FreePinned(u->origdata);
    u->origdata = nullptr;
    delete u;
  }
};

}  // namespace

cv::MatAllocator* PinnedMatAllocator() {
  static PinnedAllocator* a = new PinnedAllocator;  // never destroyed: Mats may outlive statics
  return a;
}

#else
cv::MatAllocator* PinnedMatAllocator() { return nullptr; }
#endif

}  // namespace nrslam
