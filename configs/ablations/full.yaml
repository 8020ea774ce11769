# Paper Table 7, full model (the default): future queries and future loss weight 1.
model:
  init_args:
    wam:
      predictor: {future_queries: true}
    lambda_future: 1.0
