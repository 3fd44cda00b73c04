// The C++ wrapper: RAII owners, spans, exceptions with codes; engines sharing one model.
// usage: test_wrapper WEIGHTS.safetensors SWEEP.bin — prints "N passed, M failed"
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iostream>
#include <iterator>
#include <thread>
#include <type_traits>

#include "osis.hpp"

static int passed = 0, failed = 0;
#define CHECK(cond)                                                                  \
    do {                                                                             \
        if (cond) passed++;                                                          \
        else { failed++; std::cerr << __FILE__ << ":" << __LINE__ << ": " #cond "\n"; } \
    } while (0)

static_assert(!std::is_copy_constructible<osis::Engine>::value, "engines are move-only");
static_assert(std::is_move_constructible<osis::Engine>::value, "engines move");
static_assert(!std::is_copy_constructible<osis::Result>::value, "results are move-only");

template <typename F>
static int32_t code_of(F f) {
    try {
        f();
    } catch (const osis::Error &e) {
        return e.code();
    }
    return OSIS_OK;
}

int main(int argc, char **argv) {
    if (argc != 3) {
        std::cerr << "usage: " << argv[0] << " WEIGHTS SWEEP.bin\n";
        return 2;
    }
    std::ifstream in(argv[2], std::ios::binary);
    std::vector<char> bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
    std::vector<float> points(bytes.size() / sizeof(float));
    std::memcpy(points.data(), bytes.data(), points.size() * sizeof(float));

    osis::Model model = osis::Model::load(argv[1]);
    osis::Engine engine(model);
    engine.push_sweep(points, 4, 0);
    osis::Result r = engine.segment();
    CHECK(r.num_points() == points.size() / 4);
    CHECK(r.class_ids().size() == r.num_points());
    std::size_t with_instance = 0;
    for (uint32_t id : r.instance_ids()) with_instance += id != 0;
    std::size_t in_instances = 0;
    for (const osis_instance &i : r.instances()) in_instances += i.num_points;
    CHECK(with_instance == in_instances);
    CHECK(r.timings().total_ms > 0);
    CHECK(engine.class_name(0) == "vehicle" && engine.class_name(OSIS_CLASS_IGNORED) == "ignored");

    // Errors become exceptions with their codes; the engine keeps working.
    CHECK(code_of([&] { engine.push_sweep(points, 4, 0); }) == OSIS_ERR_BAD_SWEEP);
    CHECK(code_of([&] { engine.push_sweep(points.data(), 0, 4, 10); }) == OSIS_ERR_BAD_SWEEP);
    CHECK(code_of([&] { osis::Engine e("/nonexistent.safetensors"); }) == OSIS_ERR_IO);
    osis_options o = osis::default_options();
    o.beta = -0.0f;  // 0 is a valid beta: embedding distance only
    CHECK(code_of([&] { osis::Engine e(model, &o); }) == OSIS_OK);
    o.dbscan_eps = 0.0f;
    CHECK(code_of([&] { osis::Engine e(model, &o); }) == OSIS_ERR_INVALID_ARGUMENT);
    engine.reset();
    CHECK(code_of([&] { (void)engine.segment(); }) == OSIS_ERR_NO_SWEEP);
    engine.push_sweep(points, 4, 1);
    CHECK(engine.segment().num_points() == points.size() / 4);

    // Moved-from owners are empty; the moved-to one works.
    osis::Engine moved = std::move(engine);
    CHECK(moved.num_sweeps() == 1);

    // Two engines on one model, in two threads, agree.
    std::vector<int32_t> a, b;
    std::thread t1([&] { osis::Engine e(model); e.push_sweep(points, 4, 0); a = e.segment().class_ids().to_vector(); });
    std::thread t2([&] { osis::Engine e(model); e.push_sweep(points, 4, 0); b = e.segment().class_ids().to_vector(); });
    t1.join();
    t2.join();
    CHECK(!a.empty() && a == b);

    std::vector<float> f = {0, 0.5f, 1.0f, 5.0f};
    CHECK((osis::dbscan(f, 1, 0.5f, 2) == std::vector<int32_t>{0, 0, 0, -1}));
    CHECK(code_of([&] { osis::dbscan(f, 1, -1.0f, 2); }) == OSIS_ERR_INVALID_ARGUMENT);

    std::printf("%d passed, %d failed\n", passed, failed);
    return failed == 0 ? 0 : 1;
}
