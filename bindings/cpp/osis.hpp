// osis.hpp — header-only C++17 wrapper of the OSIS C API (osis.h).
//
// Move-only owners (osis::Model, osis::Engine, osis::Result) free their handle on destruction;
// every failure throws osis::Error carrying the status code and the library's message.
// Arrays come out as osis::Span views valid while their Result lives.
#ifndef OSIS_HPP
#define OSIS_HPP

#include <cstddef>
#include <cstdint>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "osis.h"

namespace osis {

/// A failure of the library: `code()` is one of the OSIS_ERR_* codes.
class Error : public std::runtime_error {
  public:
    Error(int32_t code, const std::string &message)
        : std::runtime_error(std::string(osis_status_name(code)) + ": " + message), code_(code) {}
    int32_t code() const noexcept { return code_; }

  private:
    int32_t code_;
};

namespace detail {
inline void check(int32_t status) {
    if (status != OSIS_OK) throw Error(status, osis_last_error_message());
}
struct ModelFree { void operator()(osis_model *m) const noexcept { osis_model_free(m); } };
struct EngineFree { void operator()(osis_engine *e) const noexcept { osis_free(e); } };
struct ResultFree { void operator()(osis_result *r) const noexcept { osis_result_free(r); } };
}  // namespace detail

/// A read-only view of contiguous values (std::span arrives only in C++20).
template <typename T>
class Span {
  public:
    Span(const T *data, std::size_t size) : data_(data), size_(size) {}
    const T *data() const noexcept { return data_; }
    std::size_t size() const noexcept { return size_; }
    bool empty() const noexcept { return size_ == 0; }
    const T &operator[](std::size_t i) const noexcept { return data_[i]; }
    const T *begin() const noexcept { return data_; }
    const T *end() const noexcept { return data_ + size_; }
    std::vector<T> to_vector() const { return std::vector<T>(begin(), end()); }

  private:
    const T *data_;
    std::size_t size_;
};

/// Options with every field at "the model's default"; set what you need.
inline osis_options default_options() {
    osis_options o;
    osis_options_default(&o);
    return o;
}

/// Loaded weights, shareable by any number of engines on any threads.
class Model {
  public:
    static Model load(const std::string &weights_path) {
        osis_model *m = nullptr;
        detail::check(osis_model_load(weights_path.c_str(), &m));
        return Model(m);
    }
    static Model from_memory(const void *data, std::size_t size) {
        osis_model *m = nullptr;
        detail::check(osis_model_load_from_memory(static_cast<const uint8_t *>(data), size, &m));
        return Model(m);
    }
    const osis_model *get() const noexcept { return handle_.get(); }

  private:
    explicit Model(osis_model *m) : handle_(m) {}
    std::unique_ptr<osis_model, detail::ModelFree> handle_;
};

/// The segmentation of one sweep.
class Result {
  public:
    std::size_t num_points() const noexcept { return osis_result_num_points(handle_.get()); }
    /// Per point: class index, OSIS_CLASS_UNKNOWN or OSIS_CLASS_IGNORED.
    Span<int32_t> class_ids() const noexcept { return {osis_result_class_ids(handle_.get()), num_points()}; }
    /// Per point: 0 for none, else an instance id.
    Span<uint32_t> instance_ids() const noexcept { return {osis_result_instance_ids(handle_.get()), num_points()}; }
    std::vector<osis_instance> instances() const {
        std::vector<osis_instance> out(osis_result_num_instances(handle_.get()));
        for (std::size_t i = 0; i < out.size(); i++) detail::check(osis_result_get_instance(handle_.get(), i, &out[i]));
        return out;
    }
    osis_timings timings() const {
        osis_timings t;
        detail::check(osis_result_get_timings(handle_.get(), &t));
        return t;
    }

  private:
    friend class Engine;
    explicit Result(osis_result *r) : handle_(r) {}
    std::unique_ptr<osis_result, detail::ResultFree> handle_;
};

/// One sensor stream. Use from one thread at a time.
class Engine {
  public:
    explicit Engine(const std::string &weights_path, const osis_options *options = nullptr) {
        osis_engine *e = nullptr;
        detail::check(osis_create(weights_path.c_str(), options, &e));
        handle_.reset(e);
    }
    explicit Engine(const Model &model, const osis_options *options = nullptr) {
        osis_engine *e = nullptr;
        detail::check(osis_create_with_model(model.get(), options, &e));
        handle_.reset(e);
    }

    /// `points`: `stride` floats per point (x, y, z first); `pose`: 16 doubles row-major or nullptr.
    void push_sweep(const float *points, std::size_t num_points, std::size_t stride, int64_t timestamp_ns,
                    const double *sensor_to_world = nullptr) {
        detail::check(osis_push_sweep(handle_.get(), points, num_points, stride, timestamp_ns, sensor_to_world));
    }
    void push_sweep(const std::vector<float> &points, std::size_t stride, int64_t timestamp_ns,
                    const double *sensor_to_world = nullptr) {
        push_sweep(points.data(), stride ? points.size() / stride : 0, stride, timestamp_ns, sensor_to_world);
    }
    [[nodiscard]] Result segment() {
        osis_result *r = nullptr;
        detail::check(osis_segment(handle_.get(), &r));
        return Result(r);
    }
    void reset() { detail::check(osis_reset(handle_.get())); }
    std::size_t num_sweeps() const noexcept { return osis_num_sweeps(handle_.get()); }
    std::size_t num_classes() const noexcept { return osis_num_classes(handle_.get()); }
    /// "vehicle", ..., "unknown", "ignored"; empty for an invalid id.
    std::string class_name(int32_t class_id) const {
        const char *n = osis_class_name(handle_.get(), class_id);
        return n ? n : "";
    }

  private:
    std::unique_ptr<osis_engine, detail::EngineFree> handle_;
};

/// Exact DBSCAN; returns one label per point (-1 = noise).
inline std::vector<int32_t> dbscan(const std::vector<float> &features, std::size_t dim, float eps,
                                   uint32_t min_points) {
    std::size_t n = dim ? features.size() / dim : 0;
    std::vector<int32_t> labels(n);
    detail::check(osis_dbscan(features.data(), n, dim, eps, min_points, labels.data()));
    return labels;
}

}  // namespace osis

#endif  // OSIS_HPP
