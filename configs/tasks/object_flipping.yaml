task: {name: object_flipping}
