task: {name: whiteboard_wiping}
