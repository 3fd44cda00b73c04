/* Two LiDARs, one model: load the weights once, run one engine per sensor on its own thread.
 * usage: two_sessions WEIGHTS.safetensors SWEEP.bin */
#include <pthread.h>

#include "common.h"

struct job {
    const osis_model *model;
    const float *points;
    size_t num_points, stride;
    size_t num_instances;
    int status;
};

static void *run(void *arg) {
    struct job *job = (struct job *)arg;
    osis_engine *engine = NULL;
    osis_result *result = NULL;
    int frame;
    job->status = osis_create_with_model(job->model, NULL, &engine);
    for (frame = 0; job->status == OSIS_OK && frame < 2; frame++) {
        job->status = osis_push_sweep(engine, job->points, job->num_points, job->stride, frame * 100000000LL, NULL);
        if (job->status == OSIS_OK) job->status = osis_segment(engine, &result);
        if (job->status == OSIS_OK) {
            job->num_instances = osis_result_num_instances(result);
            osis_result_free(result);
        }
    }
    if (job->status != OSIS_OK) fprintf(stderr, "thread: %s\n", osis_last_error_message());
    osis_free(engine);
    return NULL;
}

int main(int argc, char **argv) {
    osis_model *model = NULL;
    struct job jobs[2];
    pthread_t threads[2];
    size_t count;
    float *points;
    int i;
    if (argc != 3) {
        fprintf(stderr, "usage: %s WEIGHTS.safetensors SWEEP.bin\n", argv[0]);
        return 2;
    }
    check(osis_model_load(argv[1], &model), "osis_model_load");
    points = read_floats(argv[2], &count);
    for (i = 0; i < 2; i++) {
        jobs[i].model = model;
        jobs[i].points = points;
        jobs[i].stride = stride_of(argv[2]);
        jobs[i].num_points = count / jobs[i].stride;
        jobs[i].num_instances = 0;
        pthread_create(&threads[i], NULL, run, &jobs[i]);
    }
    for (i = 0; i < 2; i++) pthread_join(threads[i], NULL);
    osis_model_free(model);
    free(points);
    for (i = 0; i < 2; i++) {
        if (jobs[i].status != OSIS_OK) return 1;
        printf("sensor %d: %zu instances\n", i, jobs[i].num_instances);
    }
    if (jobs[0].num_instances != jobs[1].num_instances) {
        fprintf(stderr, "the same sweep gave different results on the two engines\n");
        return 1;
    }
    return 0;
}
