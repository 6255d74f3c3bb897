/recorder:
  ros__parameters:
    exclude: ^/(rosout|parameter_events)$
