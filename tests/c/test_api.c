/* The C API through the header alone: every accessor, every bad input (code, message, and the
 * engine still working afterwards), osis_dbscan against a reference, versions.
 * usage: test_api WEIGHTS.safetensors  — prints "N passed, M failed" */
#include <math.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "osis.h"

static int passed = 0, failed = 0;

#define CHECK(cond)                                                       \
    do {                                                                  \
        if (cond) {                                                       \
            passed++;                                                     \
        } else {                                                          \
            failed++;                                                     \
            fprintf(stderr, "%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond); \
        }                                                                 \
    } while (0)

/* The call returned `code` and the thread's message mentions `needle`. */
#define CHECK_ERR(call, code, needle)                                                     \
    do {                                                                                  \
        int32_t s_ = (call);                                                              \
        CHECK(s_ == (code));                                                              \
        if (strstr(osis_last_error_message(), (needle)) == NULL) {                        \
            failed++;                                                                     \
            fprintf(stderr, "%s:%d: message \"%s\" lacks \"%s\"\n", __FILE__, __LINE__,   \
                    osis_last_error_message(), (needle));                                 \
        } else {                                                                          \
            passed++;                                                                     \
        }                                                                                 \
    } while (0)

#define N_POINTS 600

static void make_sweep(float *pts, float shift) {
    int i;
    for (i = 0; i < N_POINTS; i++) {
        float a = (float)i * 0.05f;
        pts[4 * i + 0] = (2.0f + (float)(i % 7)) * cosf(a) + shift;
        pts[4 * i + 1] = (2.0f + (float)(i % 7)) * sinf(a);
        pts[4 * i + 2] = (i % 3 == 0) ? -1.0f : -1.73f;
        pts[4 * i + 3] = 0.5f;
    }
    pts[4 * 5 + 0] = NAN;       /* dropped, reported as ignored */
    pts[4 * 6 + 0] = 1000.0f;   /* outside the region: ignored */
}

static const double IDENTITY[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};

static void test_versions(void) {
    unsigned packed = ((unsigned)OSIS_VERSION_MAJOR << 16) | ((unsigned)OSIS_VERSION_MINOR << 8) | OSIS_VERSION_PATCH;
    char expect[64];
    snprintf(expect, sizeof expect, "%d.%d.%d", OSIS_VERSION_MAJOR, OSIS_VERSION_MINOR, OSIS_VERSION_PATCH);
    CHECK(strcmp(osis_version_string(), OSIS_VERSION_STRING) == 0);
    CHECK(strcmp(expect, OSIS_VERSION_STRING) == 0);
    CHECK(osis_version_number() == OSIS_VERSION_NUMBER);
    CHECK(packed == OSIS_VERSION_NUMBER);
    CHECK(strcmp(osis_status_name(OSIS_ERR_BAD_SWEEP), "OSIS_ERR_BAD_SWEEP") == 0);
    CHECK(strcmp(osis_status_name(12345), "unknown status") == 0);
}

static void test_segment(osis_engine *e) {
    float pts[4 * N_POINTS];
    osis_result *r = NULL;
    size_t i, n, ninst, counted = 0;
    const int32_t *cls;
    const uint32_t *ids;
    osis_timings t;
    osis_instance inst;
    double pose[16];
    memcpy(pose, IDENTITY, sizeof pose);
    make_sweep(pts, 0.0f);
    CHECK(osis_push_sweep(e, pts, N_POINTS, 4, 1000, NULL) == OSIS_OK);
    pose[3] = 0.8; /* the car moved 0.8 m forward */
    make_sweep(pts, -0.8f);
    CHECK(osis_push_sweep(e, pts, N_POINTS, 4, 2000, pose) == OSIS_OK);
    CHECK(osis_num_sweeps(e) == 2);
    CHECK(osis_segment(e, &r) == OSIS_OK);
    n = osis_result_num_points(r);
    CHECK(n == N_POINTS);
    cls = osis_result_class_ids(r);
    ids = osis_result_instance_ids(r);
    CHECK(cls != NULL && ids != NULL);
    CHECK(cls[5] == OSIS_CLASS_IGNORED && cls[6] == OSIS_CLASS_IGNORED);
    for (i = 0; i < n; i++) {
        if (i == 5 || i == 6) continue;
        if (!(cls[i] == OSIS_CLASS_UNKNOWN || (cls[i] >= 0 && (size_t)cls[i] < osis_num_classes(e)))) {
            CHECK(0);
            break;
        }
    }
    ninst = osis_result_num_instances(r);
    for (i = 0; i < ninst; i++) {
        size_t p, members = 0;
        CHECK(osis_result_get_instance(r, i, &inst) == OSIS_OK);
        for (p = 0; p < n; p++) members += ids[p] == inst.id;
        CHECK(members == inst.num_points);
        CHECK(inst.is_unknown == (inst.class_id == OSIS_CLASS_UNKNOWN));
        counted += members;
    }
    for (i = 0; i < n; i++) counted -= ids[i] != 0;
    CHECK(counted == 0); /* every instance id on a point belongs to an instance */
    CHECK_ERR(osis_result_get_instance(r, ninst, &inst), OSIS_ERR_INVALID_ARGUMENT, "out of range");
    CHECK_ERR(osis_result_get_instance(r, 0, NULL), OSIS_ERR_NULL_ARGUMENT, "out");
    CHECK(osis_result_get_timings(r, &t) == OSIS_OK);
    CHECK(t.total_ms > 0.0 && t.network_ms > 0.0 && t.total_ms >= t.network_ms);
    CHECK(strcmp(osis_class_name(e, 0), "vehicle") == 0);
    CHECK(strcmp(osis_class_name(e, OSIS_CLASS_UNKNOWN), "unknown") == 0);
    CHECK(osis_class_name(e, 99) == NULL);
    CHECK(osis_class_label_id(e, 3) == 10 && osis_class_label_id(e, OSIS_CLASS_UNKNOWN) == 255);
    osis_result_free(r);
    /* NULL results read as empty. */
    CHECK(osis_result_num_points(NULL) == 0 && osis_result_class_ids(NULL) == NULL);
    osis_result_free(NULL);
}

static void test_bad_inputs(osis_engine *e, const char *weights) {
    float pts[4 * N_POINTS];
    osis_result *r = NULL;
    osis_engine *e2 = NULL;
    osis_options o;
    double shear[16];
    memcpy(shear, IDENTITY, sizeof shear);
    shear[1] = 0.4;
    make_sweep(pts, 0.0f);

    CHECK_ERR(osis_push_sweep(NULL, pts, N_POINTS, 4, 5000, NULL), OSIS_ERR_NULL_ARGUMENT, "engine");
    CHECK_ERR(osis_push_sweep(e, NULL, N_POINTS, 4, 5000, NULL), OSIS_ERR_NULL_ARGUMENT, "points");
    CHECK_ERR(osis_push_sweep(e, pts, 0, 4, 5000, NULL), OSIS_ERR_BAD_SWEEP, "no points");
    CHECK_ERR(osis_push_sweep(e, pts, N_POINTS, 2, 5000, NULL), OSIS_ERR_BAD_SWEEP, "at least 3");
    CHECK_ERR(osis_push_sweep(e, pts, N_POINTS, 4, 2000, NULL), OSIS_ERR_BAD_SWEEP, "strictly increase");
    CHECK_ERR(osis_push_sweep(e, pts, N_POINTS, 4, 5000, shear), OSIS_ERR_BAD_SWEEP, "orthonormal");
    CHECK_ERR(osis_segment(e, NULL), OSIS_ERR_NULL_ARGUMENT, "out_result");
    CHECK_ERR(osis_segment(NULL, &r), OSIS_ERR_NULL_ARGUMENT, "engine");
    /* The engine is still usable, with its two sweeps. */
    CHECK(osis_num_sweeps(e) == 2);
    CHECK(osis_push_sweep(e, pts, N_POINTS, 4, 5000, NULL) == OSIS_OK);
    CHECK(osis_segment(e, &r) == OSIS_OK);
    osis_result_free(r);

    /* segment before any sweep */
    CHECK(osis_reset(e) == OSIS_OK);
    CHECK_ERR(osis_segment(e, &r), OSIS_ERR_NO_SWEEP, "no sweep");
    CHECK(osis_push_sweep(e, pts, N_POINTS, 4, 1, NULL) == OSIS_OK);

    /* creation errors */
    CHECK_ERR(osis_create(NULL, NULL, &e2), OSIS_ERR_NULL_ARGUMENT, "weights_path");
    CHECK_ERR(osis_create(weights, NULL, NULL), OSIS_ERR_NULL_ARGUMENT, "out_engine");
    CHECK_ERR(osis_create("/nonexistent/w.safetensors", NULL, &e2), OSIS_ERR_IO, "/nonexistent/w.safetensors");
    CHECK_ERR(osis_create_from_memory((const uint8_t *)"garbage!garbage!", 16, NULL, &e2), OSIS_ERR_BAD_WEIGHTS,
              "truncated or corrupt");
    osis_options_default(&o);
    o.beta = 1.5f;
    CHECK_ERR(osis_create(weights, &o, &e2), OSIS_ERR_INVALID_ARGUMENT, "beta");
    osis_options_default(&o);
    o.dbscan_min_points = 0;
    CHECK_ERR(osis_create(weights, &o, &e2), OSIS_ERR_INVALID_ARGUMENT, "dbscan_min_points");
    osis_options_default(&o);
    o.struct_size = 4;
    CHECK_ERR(osis_create(weights, &o, &e2), OSIS_ERR_INVALID_ARGUMENT, "struct_size");
    CHECK(e2 == NULL); /* out-parameters are written only on success */
    osis_options_default(&o);
    o.threads = 100000;
    CHECK_ERR(osis_create(weights, &o, &e2), OSIS_ERR_INVALID_ARGUMENT, "threads");
    osis_options_default(&o);
    o.thing_box_margin = NAN;
    CHECK_ERR(osis_create(weights, &o, &e2), OSIS_ERR_INVALID_ARGUMENT, "thing_box_margin");
    osis_options_default(&o);
    o.ground_height = 0.1; /* this model has no ground gate to set a height for */
    CHECK_ERR(osis_create(weights, &o, &e2), OSIS_ERR_INVALID_ARGUMENT, "ground_height");
    osis_options_default(&o);
    o.thing_clearance = 0.05; /* the ground gate's: this model has none */
    CHECK_ERR(osis_create(weights, &o, &e2), OSIS_ERR_INVALID_ARGUMENT, "thing_clearance");
    osis_options_default(&o);
    o.unknown_clearance = 0.02; /* the same */
    CHECK_ERR(osis_create(weights, &o, &e2), OSIS_ERR_INVALID_ARGUMENT, "unknown_clearance");
    osis_options_default(&o);
    o.ground_removal = INFINITY; /* a height, or 0 for none */
    CHECK_ERR(osis_create(weights, &o, &e2), OSIS_ERR_INVALID_ARGUMENT, "ground_removal");
    osis_options_default(&o);
    o.noise_attach = INFINITY; /* a radius, or 0 for none */
    CHECK_ERR(osis_create(weights, &o, &e2), OSIS_ERR_INVALID_ARGUMENT, "noise_attach");
    osis_options_default(&o);
    o.absorb_ratio = 0.3; /* this model has no fragment absorption: a ratio needs a gap */
    CHECK_ERR(osis_create(weights, &o, &e2), OSIS_ERR_INVALID_ARGUMENT, "absorb_gap");
    o.absorb_gap = 0.0; /* a gap must be > 0 */
    CHECK_ERR(osis_create(weights, &o, &e2), OSIS_ERR_INVALID_ARGUMENT, "max_gap");
    o.absorb_gap = 0.3;
    CHECK(osis_create(weights, &o, &e2) == OSIS_OK);
    osis_free(e2);
    osis_options_default(&o);
    o.k_nearest = 2;
    o.thing_box_margin = INFINITY; /* no box gate, as in the paper */
    o.ground_height = INFINITY;    /* no ground gate */
    o.ground_removal = 0.25;       /* unknown points within 0.25 m of the ground join no cluster alone */
    o.noise_attach = 0.15;         /* noise within 0.15 m of a clustered point joins its cluster */
    CHECK(osis_create(weights, &o, &e2) == OSIS_OK);
    osis_free(e2);
    /* an older header's struct ends before `threads` and is still accepted */
    osis_options_default(&o);
    o.struct_size = offsetof(osis_options, threads);
    e2 = NULL;
    CHECK(osis_create(weights, &o, &e2) == OSIS_OK);
    osis_free(e2);
    osis_free(NULL);
}

static void test_model_sharing(const char *weights) {
    osis_model *m = NULL;
    osis_engine *a = NULL, *b = NULL;
    osis_result *ra = NULL, *rb = NULL;
    osis_options one_thread;
    float pts[4 * N_POINTS];
    make_sweep(pts, 0.0f);
    osis_options_default(&one_thread);
    one_thread.threads = 1; /* b runs on a pool of its own: same results as a on the shared one */
    CHECK_ERR(osis_model_load(NULL, &m), OSIS_ERR_NULL_ARGUMENT, "weights_path");
    CHECK(osis_model_load(weights, &m) == OSIS_OK);
    CHECK(osis_create_with_model(m, NULL, &a) == OSIS_OK);
    CHECK(osis_create_with_model(m, &one_thread, &b) == OSIS_OK);
    osis_model_free(m); /* engines keep the model alive */
    CHECK(osis_push_sweep(a, pts, N_POINTS, 4, 1, IDENTITY) == OSIS_OK);
    CHECK(osis_push_sweep(b, pts, N_POINTS, 4, 1, IDENTITY) == OSIS_OK);
    CHECK(osis_segment(a, &ra) == OSIS_OK && osis_segment(b, &rb) == OSIS_OK);
    osis_free(a); /* results outlive their engine */
    CHECK(memcmp(osis_result_class_ids(ra), osis_result_class_ids(rb), N_POINTS * sizeof(int32_t)) == 0);
    CHECK(memcmp(osis_result_instance_ids(ra), osis_result_instance_ids(rb), N_POINTS * sizeof(uint32_t)) == 0);
    osis_result_free(ra);
    osis_result_free(rb);
    osis_free(b);
}

static float d2(const float *f, int dim, int a, int b) {
    float s = 0;
    int k;
    for (k = 0; k < dim; k++) {
        float d = f[a * dim + k] - f[b * dim + k];
        s += d * d;
    }
    return s;
}

/* O(n²) DBSCAN as scikit-learn runs it. */
static void reference_dbscan(const float *f, int n, int dim, float eps, int minp, int32_t *labels) {
    int *core = calloc((size_t)n, sizeof(int)), *stack = malloc(sizeof(int) * (size_t)n * (size_t)n);
    int i, j, label = 0;
    float e2 = eps * eps;
    for (i = 0; i < n; i++) {
        int c = 0;
        labels[i] = -1;
        for (j = 0; j < n; j++) c += d2(f, dim, i, j) <= e2;
        core[i] = c >= minp;
    }
    for (i = 0; i < n; i++) {
        int top = 0;
        if (labels[i] != -1 || !core[i]) continue;
        stack[top++] = i;
        while (top > 0) {
            int p = stack[--top];
            if (labels[p] != -1) continue;
            labels[p] = label;
            if (core[p])
                for (j = 0; j < n; j++)
                    if (labels[j] == -1 && d2(f, dim, p, j) <= e2) stack[top++] = j;
        }
        label++;
    }
    free(core);
    free(stack);
}

static void test_dbscan(void) {
    enum { N = 300, DIM = 4 };
    float f[N * DIM];
    int32_t got[N], want[N];
    unsigned s = 12345;
    int i, same = 1, noise = 0;
    for (i = 0; i < N * DIM; i++) {
        s = s * 1103515245u + 12345u;
        f[i] = (float)((s >> 8) % 1000) / 1000.0f * ((i / DIM) % 3 == 0 ? 3.0f : 0.4f) + (float)((i / DIM) % 4);
    }
    CHECK(osis_dbscan(f, N, DIM, 0.15f, 4, got) == OSIS_OK);
    reference_dbscan(f, N, DIM, 0.15f, 4, want);
    for (i = 0; i < N; i++) {
        same &= got[i] == want[i];
        noise += got[i] == -1;
    }
    CHECK(same);
    CHECK(noise > 0 && noise < N);
    CHECK_ERR(osis_dbscan(f, N, 0, 0.15f, 4, got), OSIS_ERR_INVALID_ARGUMENT, "dimension");
    CHECK_ERR(osis_dbscan(f, N, DIM, -1.0f, 4, got), OSIS_ERR_INVALID_ARGUMENT, "eps");
    CHECK_ERR(osis_dbscan(NULL, N, DIM, 0.15f, 4, got), OSIS_ERR_NULL_ARGUMENT, "features");
    CHECK(osis_dbscan(NULL, 0, DIM, 0.15f, 4, NULL) == OSIS_OK);
}

int main(int argc, char **argv) {
    osis_engine *e = NULL;
    if (argc != 2) {
        fprintf(stderr, "usage: %s WEIGHTS.safetensors\n", argv[0]);
        return 2;
    }
    test_versions();
    CHECK(osis_create(argv[1], NULL, &e) == OSIS_OK);
    if (e) {
        CHECK_ERR(osis_segment(e, &(osis_result *){NULL}), OSIS_ERR_NO_SWEEP, "no sweep");
        test_segment(e);
        test_bad_inputs(e, argv[1]);
        osis_free(e);
    }
    test_model_sharing(argv[1]);
    test_dbscan();
    printf("%d passed, %d failed\n", passed, failed);
    return failed == 0 ? 0 : 1;
}
