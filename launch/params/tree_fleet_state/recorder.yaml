/recorder:
  ros__parameters:
    exclude: ^/rosout$
