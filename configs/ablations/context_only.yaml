# Paper Table 7, context-only control: no future queries (hence no future loss).
model:
  init_args:
    wam:
      predictor: {future_queries: false}
    lambda_future: 0.0
