task: {name: button_pressing}
