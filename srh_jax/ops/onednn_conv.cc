// 2D convolutions on channels-last maps through oneDNN, as XLA FFI handlers for the CPU.
//
// Four handlers share one geometry (the forward convolution's strides, paddings and
// dilations):
//   srh_onednn_conv_fwd          x (B, H, W, Ci), w (KH, KW, Ci, Co) -> y (B, Ho, Wo, Co)
//   srh_onednn_conv_fwd_add      x, w, z (B, Ho, Wo, Co)            -> y + z, in z's buffer
//   srh_onednn_conv_bwd_data     dy (B, Ho, Wo, Co), w              -> dx (B, H, W, Ci)
//   srh_onednn_conv_bwd_weights  x, dy                              -> dw (KH, KW, Ci, Co)
// float32 or bfloat16, all operands of one type (bf16 accumulates in f32 inside oneDNN).
// Dilations are PyTorch's (1 = none). Primitives are built once per shape and cached;
// oneDNN may keep the weights in a blocked layout, into which they are reordered once per
// primitive, address and content (`ReorderedWeights`).
#include <cstdint>
#include <cstring>
#include <exception>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <utility>
#include <vector>

#include "oneapi/dnnl/dnnl.hpp"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using dnnl::memory;

namespace {

enum Kind : int64_t { kForward = 0, kBackwardData = 1, kBackwardWeights = 2, kForwardAdd = 3 };

struct Geometry {
  int64_t stride_h, stride_w, pad_top, pad_bottom, pad_left, pad_right, dilation_h, dilation_w;
};

// The execution arguments of (src, weights, dst) for each kind.
constexpr int kArgs[4][3] = {{DNNL_ARG_SRC, DNNL_ARG_WEIGHTS, DNNL_ARG_DST},
                             {DNNL_ARG_DIFF_SRC, DNNL_ARG_WEIGHTS, DNNL_ARG_DIFF_DST},
                             {DNNL_ARG_SRC, DNNL_ARG_DIFF_WEIGHTS, DNNL_ARG_DIFF_DST},
                             {DNNL_ARG_SRC, DNNL_ARG_WEIGHTS, DNNL_ARG_DST}};

// One cached primitive, its operands' layouts, and the reorder between the user's HWIO
// weights and its own.
struct Plan {
  dnnl::primitive conv;
  memory::desc src, dst;     // NHWC
  // Backward weights: the layouts its kernel reads (oneDNN's blocked ones, into which the NHWC
  // operands are reordered on each call; the NHWC ones where it picks those).
  memory::desc src_in, dst_in;
  dnnl::reorder src_reorder, dst_reorder;
  memory::desc weights;      // the primitive's weights (or diff weights) layout
  memory::desc user_weights; // HWIO
  bool reorder;
  dnnl::reorder weights_reorder;
  memory::desc scratchpad;
};

dnnl::engine& Engine() {
  static dnnl::engine engine(dnnl::engine::kind::cpu, 0);
  return engine;
}

std::string Shape(ffi::AnyBuffer::Dimensions d) {
  std::string out = "(";
  for (size_t i = 0; i < d.size(); ++i) out += (i ? ", " : "") + std::to_string(d[i]);
  return out + ")";
}

memory::dims Nchw(ffi::AnyBuffer::Dimensions d) { return {d[0], d[3], d[1], d[2]}; }
memory::dims Oihw(ffi::AnyBuffer::Dimensions d) { return {d[3], d[2], d[0], d[1]}; }

std::unique_ptr<Plan> MakePlan(Kind kind, memory::data_type type, const memory::dims& src,
                               const memory::dims& wei, const memory::dims& dst,
                               const Geometry& g) {
  auto& eng = Engine();
  memory::desc src_md(src, type, memory::format_tag::nhwc);
  memory::desc dst_md(dst, type, memory::format_tag::nhwc);
  memory::desc any_wei(wei, type, memory::format_tag::any);
  memory::desc user_wei(wei, type, memory::format_tag::hwio);
  memory::dims strides = {g.stride_h, g.stride_w};
  memory::dims dilates = {g.dilation_h - 1, g.dilation_w - 1};
  memory::dims pad_l = {g.pad_top, g.pad_left};
  memory::dims pad_r = {g.pad_bottom, g.pad_right};
  dnnl::primitive_attr attr, fwd_attr;
  attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
  fwd_attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
  if (kind == kForwardAdd) {
    // dst = conv(src) + dst: the sum post-op adds what the buffer holds.
    dnnl::post_ops sum;
    sum.append_sum(1.0f);
    fwd_attr.set_post_ops(sum);
  }
  auto algo = dnnl::algorithm::convolution_direct;
  dnnl::convolution_forward::primitive_desc fwd(
      dnnl::convolution_forward::desc(dnnl::prop_kind::forward_training, algo, src_md, any_wei,
                                      dst_md, strides, dilates, pad_l, pad_r),
      fwd_attr, eng);
  auto plan = std::make_unique<Plan>();
  plan->src = src_md;
  plan->dst = dst_md;
  plan->user_weights = user_wei;
  if (kind == kForward || kind == kForwardAdd) {
    plan->conv = dnnl::convolution_forward(fwd);
    plan->weights = fwd.weights_desc();
    plan->scratchpad = fwd.scratchpad_desc();
  } else if (kind == kBackwardData) {
    dnnl::convolution_backward_data::primitive_desc bwd(
        dnnl::convolution_backward_data::desc(algo, src_md, any_wei, dst_md, strides, dilates,
                                              pad_l, pad_r),
        attr, eng, fwd);
    plan->conv = dnnl::convolution_backward_data(bwd);
    plan->weights = bwd.weights_desc();
    plan->scratchpad = bwd.scratchpad_desc();
  } else {
    // On NHWC operands oneDNN's AVX2 kernel runs at about half the forward's rate; on the
    // blocked layouts it picks for itself at about the forward's, reorders included.
    memory::desc any_src(src, type, memory::format_tag::any);
    memory::desc any_dst(dst, type, memory::format_tag::any);
    dnnl::convolution_backward_weights::primitive_desc bwd(
        dnnl::convolution_backward_weights::desc(algo, any_src, any_wei, any_dst, strides,
                                                 dilates, pad_l, pad_r),
        attr, eng, fwd);
    plan->conv = dnnl::convolution_backward_weights(bwd);
    plan->weights = bwd.diff_weights_desc();
    plan->scratchpad = bwd.scratchpad_desc();
    plan->src_in = bwd.src_desc();
    plan->dst_in = bwd.diff_dst_desc();
    if (plan->src_in != src_md)
      plan->src_reorder = dnnl::reorder(dnnl::reorder::primitive_desc(eng, src_md, eng, plan->src_in));
    if (plan->dst_in != dst_md)
      plan->dst_reorder = dnnl::reorder(dnnl::reorder::primitive_desc(eng, dst_md, eng, plan->dst_in));
  }
  plan->reorder = plan->weights != user_wei;
  if (plan->reorder) {
    // Forward and backward data read the user's weights; backward weights writes them.
    plan->weights_reorder =
        kind == kBackwardWeights
            ? dnnl::reorder(dnnl::reorder::primitive_desc(eng, plan->weights, eng, user_wei))
            : dnnl::reorder(dnnl::reorder::primitive_desc(eng, user_wei, eng, plan->weights));
  }
  return plan;
}

const Plan& GetPlan(Kind kind, memory::data_type type, const memory::dims& src,
                    const memory::dims& wei, const memory::dims& dst, const Geometry& g) {
  static std::mutex mutex;
  static std::map<std::vector<int64_t>, std::unique_ptr<Plan>> plans;
  std::vector<int64_t> key = {kind, static_cast<int64_t>(type), g.stride_h, g.stride_w,
                              g.pad_top, g.pad_bottom, g.pad_left, g.pad_right, g.dilation_h,
                              g.dilation_w};
  for (const auto* dims : {&src, &wei, &dst}) key.insert(key.end(), dims->begin(), dims->end());
  std::lock_guard<std::mutex> lock(mutex);
  auto& plan = plans[key];
  if (!plan) plan = MakePlan(kind, type, src, wei, dst, g);
  return *plan;
}

// A plan's weights in its own layout, and the user's bytes they were reordered from.
struct Reordered {
  std::vector<char> user, blocked;
};

// The reordered weights of `plan` for the HWIO weights at `wei`, kept per plan and address and
// reused while the bytes there are unchanged (compared on every call). A scan's kernels are the
// same at every disparity step, so each is reordered once rather than on each of its calls
// (12% of a 256x512 evaluation). Where the weights change on every call (training steps) each
// call misses and reorders as before, and stale entries pile up until the cache passes
// kCacheBytes, when it is dropped and starts again. Entries are immutable; those in use stay
// alive through their shared_ptr.
std::shared_ptr<const Reordered> ReorderedWeights(const Plan& plan, const void* wei,
                                                  dnnl::stream& stream) {
  constexpr size_t kCacheBytes = size_t{64} << 20;
  static std::mutex mutex;
  static std::map<std::pair<const Plan*, const void*>, std::shared_ptr<const Reordered>> cache;
  static size_t bytes = 0;
  const size_t user_size = plan.user_weights.get_size(), size = plan.weights.get_size();
  const std::pair<const Plan*, const void*> key = {&plan, wei};
  std::shared_ptr<const Reordered> entry;
  {
    std::lock_guard<std::mutex> lock(mutex);
    auto found = cache.find(key);
    if (found != cache.end()) entry = found->second;
  }
  if (entry && std::memcmp(entry->user.data(), wei, user_size) == 0) return entry;
  auto fresh = std::make_shared<Reordered>();
  fresh->user.assign(static_cast<const char*>(wei), static_cast<const char*>(wei) + user_size);
  fresh->blocked.resize(size);
  auto& eng = Engine();
  memory user_w(plan.user_weights, eng, const_cast<void*>(wei));
  memory wei_m(plan.weights, eng, fresh->blocked.data());
  plan.weights_reorder.execute(stream, user_w, wei_m);
  stream.wait();
  std::lock_guard<std::mutex> lock(mutex);
  auto found = cache.find(key);
  if (found != cache.end()) {
    found->second = fresh;  // the same plan: the same sizes
    return fresh;
  }
  if (bytes + user_size + size > kCacheBytes) {
    cache.clear();
    bytes = 0;
  }
  bytes += user_size + size;
  cache.emplace(key, fresh);
  return fresh;
}

// `add`, for kForwardAdd only: the addend, which XLA places in the output's buffer.
ffi::Error Run(Kind kind, ffi::AnyBuffer a, ffi::AnyBuffer b, const ffi::AnyBuffer* add,
               ffi::Result<ffi::AnyBuffer> out, Geometry g) {
  memory::data_type type;
  auto element = a.element_type();
  if (element == ffi::DataType::F32) {
    type = memory::data_type::f32;
  } else if (element == ffi::DataType::BF16) {
    type = memory::data_type::bf16;
  } else {
    return ffi::Error::InvalidArgument("srh onednn conv: only float32 and bfloat16");
  }
  if (b.element_type() != element || out->element_type() != element ||
      a.dimensions().size() != 4 || b.dimensions().size() != 4 ||
      out->dimensions().size() != 4) {
    return ffi::Error::InvalidArgument("srh onednn conv: 4-D operands of one type expected");
  }
  // Operands by role: (src, weights, dst) buffers and their dims.
  ffi::AnyBuffer::Dimensions src_d, wei_d, dst_d;
  void *src, *wei, *dst;
  if (add && (add->element_type() != element || add->size_bytes() != out->size_bytes())) {
    return ffi::Error::InvalidArgument("srh onednn conv: the addend must match the output");
  }
  if (kind == kForward || kind == kForwardAdd) {
    src_d = a.dimensions(), wei_d = b.dimensions(), dst_d = out->dimensions();
    src = a.untyped_data(), wei = b.untyped_data(), dst = out->untyped_data();
  } else if (kind == kBackwardData) {
    dst_d = a.dimensions(), wei_d = b.dimensions(), src_d = out->dimensions();
    dst = a.untyped_data(), wei = b.untyped_data(), src = out->untyped_data();
  } else {
    src_d = a.dimensions(), dst_d = b.dimensions(), wei_d = out->dimensions();
    src = a.untyped_data(), dst = b.untyped_data(), wei = out->untyped_data();
  }
  try {
    const Plan& plan = GetPlan(kind, type, Nchw(src_d), Oihw(wei_d), Nchw(dst_d), g);
    auto& eng = Engine();
    thread_local dnnl::stream stream(eng);
    thread_local std::vector<char> scratch, blocked;
    if (scratch.size() < plan.scratchpad.get_size()) scratch.resize(plan.scratchpad.get_size());
    memory src_m(plan.src, eng, src);
    memory dst_m(plan.dst, eng, dst);
    thread_local std::vector<char> src_blocked, dst_blocked;
    if (kind == kBackwardWeights && plan.src_in != plan.src) {
      if (src_blocked.size() < plan.src_in.get_size()) src_blocked.resize(plan.src_in.get_size());
      memory blocked_m(plan.src_in, eng, src_blocked.data());
      plan.src_reorder.execute(stream, src_m, blocked_m);
      src_m = blocked_m;
    }
    if (kind == kBackwardWeights && plan.dst_in != plan.dst) {
      if (dst_blocked.size() < plan.dst_in.get_size()) dst_blocked.resize(plan.dst_in.get_size());
      memory blocked_m(plan.dst_in, eng, dst_blocked.data());
      plan.dst_reorder.execute(stream, dst_m, blocked_m);
      dst_m = blocked_m;
    }
    memory user_w(plan.user_weights, eng, wei);
    memory wei_m = user_w;
    std::shared_ptr<const Reordered> reordered;  // read weights: kept alive while in use
    if (plan.reorder && kind == kBackwardWeights) {
      if (blocked.size() < plan.weights.get_size()) blocked.resize(plan.weights.get_size());
      wei_m = memory(plan.weights, eng, blocked.data());
    } else if (plan.reorder) {
      reordered = ReorderedWeights(plan, wei, stream);
      wei_m = memory(plan.weights, eng, const_cast<char*>(reordered->blocked.data()));
    }
    memory scratch_m(plan.scratchpad, eng, scratch.data());
    if (add && add->untyped_data() != dst) {
      std::memcpy(dst, add->untyped_data(), add->size_bytes());
    }
    const int* args = kArgs[kind];
    plan.conv.execute(stream, {{args[0], src_m}, {args[1], wei_m}, {args[2], dst_m},
                               {DNNL_ARG_SCRATCHPAD, scratch_m}});
    if (kind == kBackwardWeights && plan.reorder) {
      plan.weights_reorder.execute(stream, wei_m, user_w);
    }
    stream.wait();
  } catch (const std::exception& e) {
    return ffi::Error::Internal("srh onednn conv (kind " + std::to_string(kind) + ", src " +
                                Shape(src_d) + ", weights " + Shape(wei_d) + ", dst " +
                                Shape(dst_d) + "): " + e.what());
  }
  return ffi::Error::Success();
}

template <Kind kind>
ffi::Error Handler(ffi::AnyBuffer a, ffi::AnyBuffer b, ffi::Result<ffi::AnyBuffer> out,
                   int64_t stride_h, int64_t stride_w, int64_t pad_top, int64_t pad_bottom,
                   int64_t pad_left, int64_t pad_right, int64_t dilation_h,
                   int64_t dilation_w) {
  return Run(kind, a, b, nullptr, out,
             {stride_h, stride_w, pad_top, pad_bottom, pad_left, pad_right, dilation_h,
              dilation_w});
}

ffi::Error AddHandler(ffi::AnyBuffer a, ffi::AnyBuffer b, ffi::AnyBuffer add,
                      ffi::Result<ffi::AnyBuffer> out, int64_t stride_h, int64_t stride_w,
                      int64_t pad_top, int64_t pad_bottom, int64_t pad_left, int64_t pad_right,
                      int64_t dilation_h, int64_t dilation_w) {
  return Run(kForwardAdd, a, b, &add, out,
             {stride_h, stride_w, pad_top, pad_bottom, pad_left, pad_right, dilation_h,
              dilation_w});
}

}  // namespace

// 1 if oneDNN can build a bfloat16 convolution on this CPU (it needs AVX-512), else 0.
extern "C" int SrhOnednnSupportsBf16() {
  try {
    MakePlan(kForward, memory::data_type::bf16, {1, 16, 8, 8}, {16, 16, 3, 3}, {1, 16, 8, 8},
             {1, 1, 1, 1, 1, 1, 1, 1});
    return 1;
  } catch (const std::exception&) {
    return 0;
  }
}

#define SRH_BIND(...)                                                                    \
  ffi::Ffi::Bind()                                                                       \
      .Arg<ffi::AnyBuffer>()                                                             \
      .Arg<ffi::AnyBuffer>() __VA_ARGS__                                                 \
      .Ret<ffi::AnyBuffer>()                                                             \
      .Attr<int64_t>("stride_h")                                                         \
      .Attr<int64_t>("stride_w")                                                         \
      .Attr<int64_t>("pad_top")                                                          \
      .Attr<int64_t>("pad_bottom")                                                       \
      .Attr<int64_t>("pad_left")                                                         \
      .Attr<int64_t>("pad_right")                                                        \
      .Attr<int64_t>("dilation_h")                                                       \
      .Attr<int64_t>("dilation_w")

XLA_FFI_DEFINE_HANDLER_SYMBOL(SrhOnednnConvFwd, Handler<kForward>, SRH_BIND());
XLA_FFI_DEFINE_HANDLER_SYMBOL(SrhOnednnConvBwdData, Handler<kBackwardData>, SRH_BIND());
XLA_FFI_DEFINE_HANDLER_SYMBOL(SrhOnednnConvBwdWeights, Handler<kBackwardWeights>, SRH_BIND());
XLA_FFI_DEFINE_HANDLER_SYMBOL(SrhOnednnConvFwdAdd, AddHandler,
                              SRH_BIND(.Arg<ffi::AnyBuffer>()));
