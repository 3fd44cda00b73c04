/* Segment one KITTI .bin (or nuScenes .pcd.bin) sweep and print its instances.
 * usage: segment_file WEIGHTS.safetensors SWEEP.bin */
#include "common.h"

int main(int argc, char **argv) {
    osis_engine *engine = NULL;
    osis_result *result = NULL;
    size_t count, stride;
    float *points;
    if (argc != 3) {
        fprintf(stderr, "usage: %s WEIGHTS.safetensors SWEEP.bin\n", argv[0]);
        return 2;
    }
    check(osis_create(argv[1], NULL, &engine), "osis_create");
    stride = stride_of(argv[2]);
    points = read_floats(argv[2], &count);
    check(osis_push_sweep(engine, points, count / stride, stride, 0, NULL), "osis_push_sweep");
    free(points);
    check(osis_segment(engine, &result), "osis_segment");
    print_instances(engine, result);
    osis_result_free(result);
    osis_free(engine);
    return 0;
}
